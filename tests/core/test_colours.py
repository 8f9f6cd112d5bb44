"""One colour per condition, by one rule, for the dashboard and the figures alike."""

from legibility.colours import CONDITION_COLOURS, OTHER_COLOURS, condition_colours


def test_conditions_take_their_observers_colour_unless_two_share_it():
    got = condition_colours([("people", "human"), ("Q-OBS-P cost", "Q-OBS-P"), ("Q-OBS-P paper", "Q-OBS-P"),
                             ("Q-L", "Q-L")])  # fmt: skip
    assert got["people"] == CONDITION_COLOURS["human"]  # the only human condition: the human colour
    assert got["Q-L"] == CONDITION_COLOURS["Q-L"]
    # two Q-OBS-P conditions: told apart, by their names, in the fixed order of the other colours
    assert [got["Q-OBS-P cost"], got["Q-OBS-P paper"]] == list(OTHER_COLOURS[:2])


def test_the_dashboard_uses_the_same_rule(app_client):
    from tests.factories import ADMIN, create, learning_config

    conditions = [{"observer": "human", "runs": 1}, {"observer": "Q-OBS-P", "runs": 1, "name": "P cost",
                  "shaping": "cost"}, {"observer": "Q-OBS-P", "runs": 1, "name": "P paper", "shaping": "paper"}]  # fmt: skip
    create(app_client, learning_config(conditions=conditions))
    progress = app_client.get("/api/v1/admin/studies/study", headers=ADMIN).json()
    colours = {c["condition"]: c["colour"] for c in progress["conditions"]}
    assert colours == condition_colours([("human", "human"), ("P cost", "Q-OBS-P"), ("P paper", "Q-OBS-P")])
