"""Participants: joining, the next task, answers, questionnaires, withdrawal."""
