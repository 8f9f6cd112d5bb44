"""One colour per condition, the same in every figure, study and dashboard.

Okabe-Ito colours (readable with the common colour-vision deficiencies). A
condition is coloured by its observer, so "Q-OBS-P" is the same blue in the
paper figures, the analysis report and the experimenter dashboard. The observers
that are compared with each other (Q-OBS-P, Q-OBS-D, Q-OBS-L, people) take hues
far apart: blue, reddish purple, bluish green, vermillion (never two blues), and
Q-L is black, so the four simulated observers are four hues too. Names not
listed here take the remaining colours in a fixed order.
"""

from __future__ import annotations

from collections.abc import Sequence

from legibility.observers import ObserverName
from legibility.planning import Strategy

#: The observer (or condition) name -> its colour, everywhere.
CONDITION_COLOURS: dict[str, str] = {
    ObserverName.Q_L: "#000000",
    ObserverName.Q_OBS_D: "#CC79A7",
    ObserverName.Q_OBS_P: "#0072B2",
    ObserverName.Q_OBS_L: "#009E73",
    ObserverName.HUMAN: "#D55E00",
    Strategy.LEARNED: "#E69F00",
}

#: The goals' colours on the participant pages (shuffled per participant): a workspace has at most
#: as many goals as there are colours here, so no two goals look alike.
GOAL_COLOURS: tuple[str, ...] = ("#E69F00", "#56B4E9", "#009E73", "#F0E442", "#0072B2", "#D55E00", "#CC79A7", "#999999")

#: Colours for names not in CONDITION_COLOURS, in order of first use.
OTHER_COLOURS: tuple[str, ...] = ("#56B4E9", "#F0E442", "#999999", "#882255", "#44AA99", "#117733")


def condition_colour(name: str, *, others: list[str] | None = None) -> str:
    """The colour of a condition (by its observer's name).

    ``others`` is the caller's list of unlisted names seen so far; an unlisted
    name is appended to it and coloured by its position there, so one figure
    never gives two unlisted conditions the same colour.
    """
    if name in CONDITION_COLOURS:
        return CONDITION_COLOURS[name]
    if others is None:
        return OTHER_COLOURS[0]
    if name not in others:
        others.append(name)
    return OTHER_COLOURS[others.index(name) % len(OTHER_COLOURS)]


def condition_colours(conditions: Sequence[tuple[str, str]]) -> dict[str, str]:
    """The colours of a study's conditions, given as (name, observer) pairs in study order.

    A condition is coloured by its name when that is a listed one, else by its
    observer when no other condition of the study shares that observer, else by
    its name (two Q-OBS-P conditions with other shapings get two colours). The
    dashboard and the analysis figures both use this, so a condition has the
    same colour in both.
    """
    observers = [observer for _, observer in conditions]
    others: list[str] = []
    out = {}
    for name, observer in conditions:
        key = name if name in CONDITION_COLOURS or observers.count(observer) > 1 else observer
        out[name] = condition_colour(key, others=others)
    return out
