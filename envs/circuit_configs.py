"""Circuit-v0's 80 configurations, their fixed split and their instruction text.

Kept apart from the task so that the table, the split and the parser load
without a simulator.

## The table
A configuration puts a *load* in slot L and *conductors* in the other slots
it uses, and says which end is assembled first:

- loads: red LED, green LED, colorful LED, lamp, motor;
- 2-piece: a load in L and one of {snap wire, switch, press button} in R
  (M stays empty): 5 x 3 = 15;
- 3-piece: a load in L and an ordered (M, R) pair from {(wire, wire),
  (wire, switch), (wire, button), (switch, wire), (button, wire)}:
  5 x 5 = 25;
- each in two assembly orders: left-first (L, then M, then R) or
  right-first (R, then M, then L): (15 + 25) x 2 = 80.

Ids are stable: 0..29 are the 2-piece configurations, 30..79 the 3-piece
ones; within each, load-major (in the order above), then partner (in the
order above), then order (left-first before right-first). So
``id = 2 * (3 * load + partner) + order`` for 2-piece and
``id = 30 + 2 * (5 * load + pair) + order`` for 3-piece. A switch or press
button makes a configuration one *with a control*: 20 2-piece and 40
3-piece configurations have one, 10 of each have none.

## The split (compositional, fixed)
:data:`TRAIN_IDS` (20) and :data:`TEST_IDS` (the other 60). Train holds,
for load ``i`` (0..4), four configurations: 2-piece with partner
``i % 3`` in order ``i % 2`` and with partner ``(i + 1) % 3`` in order
``(i + 1) % 2``; 3-piece with pair ``i`` in order ``i % 2`` and with pair
``(i + 2) % 5`` in order ``(i + 1) % 2``. So every load, every 2-piece
partner, every 3-piece pair and both orders are seen in training, while 60
of their combinations are held out. The ids are written out below; a test
checks they follow the rule.

## Instruction text
``"assemble red LED in left, switch in right, left first"`` (2-piece) and
``"assemble lamp in left, snap wire in middle, press button in right, right
first"`` (3-piece): the pieces from left to right with their slots, then the
order. :func:`parse_instruction` reads it back.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import cache, cached_property

from ltbench.core.errors import ConfigError, UnknownNameError

LOADS = ("red_led", "green_led", "colorful_led", "lamp", "motor")
CONDUCTORS = ("wire", "switch", "button")
CONTROLS = ("switch", "button")
KINDS = LOADS + CONDUCTORS
"""Every component kind (the two snap wires share the kind ``wire``)."""
SLOTS = ("L", "M", "R")
SLOT_WORDS = {"L": "left", "M": "middle", "R": "right"}
ORDERS = ("left_first", "right_first")
ORDER_WORDS = {"left_first": "left first", "right_first": "right first"}
DISPLAY = {"red_led": "red LED", "green_led": "green LED", "colorful_led": "colorful LED",
           "lamp": "lamp", "motor": "motor", "wire": "snap wire", "switch": "switch",
           "button": "press button"}
TWO_PIECE_PARTNERS = ("wire", "switch", "button")
THREE_PIECE_PAIRS = (("wire", "wire"), ("wire", "switch"), ("wire", "button"),
                     ("switch", "wire"), ("button", "wire"))
N_CONFIGS = 80
TRAIN_IDS = (0, 3, 30, 35, 9, 10, 43, 46, 16, 13, 54, 59, 19, 20, 67, 60, 26, 29, 78, 73)
"""The 20 training configurations (the rule in the module docstring)."""
TEST_IDS = tuple(i for i in range(N_CONFIGS) if i not in TRAIN_IDS)
SPLITS = {"train": TRAIN_IDS, "test": TEST_IDS}
ONE_SHOT_INSTRUCTION = "assemble circuit"


@dataclass(frozen=True)
class CircuitConfig:
    """One target configuration: what goes in each slot, and the order."""

    id: int
    load: str
    middle: str | None
    """The kind in M, or ``None`` (2-piece)."""
    right: str
    order: str
    """``"left_first"`` or ``"right_first"``."""

    # Derived once per configuration (it is frozen): the step reads them.
    @cached_property
    def pieces(self) -> int:
        return 2 if self.middle is None else 3

    @cached_property
    def control(self) -> str | None:
        """The configuration's switch or press button, or ``None``."""
        for kind in (self.middle, self.right):
            if kind in CONTROLS:
                return kind
        return None

    @property
    def slots(self) -> dict[str, str]:
        """Slot -> kind, for the slots this configuration fills (a new dict)."""
        return dict(self._slots)

    @cached_property
    def _slots(self) -> dict[str, str]:
        out = {"L": self.load, "R": self.right}
        if self.middle is not None:
            out["M"] = self.middle
        return dict(sorted(out.items(), key=lambda kv: SLOTS.index(kv[0])))

    @cached_property
    def sequence(self) -> tuple[str, ...]:
        """The slots in assembly order."""
        slots = tuple(self._slots)
        return slots if self.order == "left_first" else slots[::-1]

    @cached_property
    def milestones(self) -> tuple[str, ...]:
        """The rubric's milestones: one per piece, then ``turn_on`` with a control."""
        names = ("place_first", "place_second", "place_third")[: self.pieces]
        return names + (("turn_on",) if self.control else ())

    @cached_property
    def instruction(self) -> str:
        pieces = ", ".join(f"{DISPLAY[kind]} in {SLOT_WORDS[slot]}"
                           for slot, kind in self._slots.items())
        return f"assemble {pieces}, {ORDER_WORDS[self.order]}"


@cache
def all_configs() -> tuple[CircuitConfig, ...]:
    """The 80 configurations, indexed by id."""
    out: list[CircuitConfig] = []
    for li, load in enumerate(LOADS):
        for pi, partner in enumerate(TWO_PIECE_PARTNERS):
            for oi, order in enumerate(ORDERS):
                out.append(CircuitConfig(2 * (3 * li + pi) + oi, load, None, partner, order))
    for li, load in enumerate(LOADS):
        for pi, (middle, right) in enumerate(THREE_PIECE_PAIRS):
            for oi, order in enumerate(ORDERS):
                out.append(CircuitConfig(30 + 2 * (5 * li + pi) + oi, load, middle, right, order))
    assert [c.id for c in out] == list(range(N_CONFIGS))
    return tuple(out)


def config(config_id: int) -> CircuitConfig:
    """The configuration with this id; a bad id raises ``ConfigError``."""
    if isinstance(config_id, bool) or not isinstance(config_id, int) or not (
            0 <= config_id < N_CONFIGS):
        raise ConfigError(f"config must be an integer id in [0, {N_CONFIGS - 1}], "
                          f"got {config_id!r}")
    return all_configs()[config_id]


def split_ids(split: str) -> tuple[int, ...]:
    """The ids of a split (``"train"`` or ``"test"``)."""
    if split not in SPLITS:
        raise UnknownNameError("split", split, SPLITS)
    return SPLITS[split]


def split_of(config_id: int) -> str:
    return "train" if config(config_id).id in TRAIN_IDS else "test"


_WORD_KIND = {v: k for k, v in DISPLAY.items()}
_WORD_SLOT = {v: k for k, v in SLOT_WORDS.items()}
_WORD_ORDER = {v: k for k, v in ORDER_WORDS.items()}
_PIECE = re.compile(r"^(?P<kind>.+) in (?P<slot>left|middle|right)$")


def parse_instruction(text: str) -> CircuitConfig:
    """The configuration an instruction names (the inverse of
    :attr:`CircuitConfig.instruction`). Text that names no configuration
    raises ``ConfigError`` saying which part is wrong."""
    if not text.startswith("assemble "):
        raise ConfigError(f"instruction must start with 'assemble ', got {text!r}")
    *pieces, order_words = [p.strip() for p in text[len("assemble "):].split(",")]
    if order_words not in _WORD_ORDER:
        raise ConfigError(f"instruction must end with one of {sorted(_WORD_ORDER)}, "
                          f"got {order_words!r}")
    slots: dict[str, str] = {}
    for piece in pieces:
        m = _PIECE.match(piece)
        if m is None or m["kind"] not in _WORD_KIND:
            raise ConfigError(f"cannot read the piece {piece!r} (want '<component> in "
                              f"<left|middle|right>', components {sorted(_WORD_KIND)})")
        slot = _WORD_SLOT[m["slot"]]
        if slot in slots:
            raise ConfigError(f"slot {m['slot']!r} is named twice in {text!r}")
        slots[slot] = _WORD_KIND[m["kind"]]
    order = _WORD_ORDER[order_words]
    for c in all_configs():
        if c.slots == slots and c.order == order:
            return c
    raise ConfigError(f"{text!r} names no configuration of the table (a load in left, "
                      f"conductors in the others)")
