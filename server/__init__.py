"""The study server: participants, learners and the experimenter's API."""

#: Where ``legibility serve`` keeps its data unless told otherwise (embedded SQLite).
DEFAULT_DATABASE_URL = "sqlite:///./data/legibility.sqlite"
