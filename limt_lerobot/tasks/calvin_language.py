"""CALVIN's own instructions for the tasks the CALVIN backend runs (data, as CALVIN publishes it).

Source: github.com/mees/calvin at ``CALVIN_COMMIT``: ``calvin_models/conf/annotations/new_playtable.yaml``
(the training directives, from which CALVIN's annotator samples each window's instruction; unchanged since
59e8578) and ``new_playtable_validation.yaml`` (one validation directive per task, the one CALVIN's evaluation
and the paper use). The validation file is the one of f924b49 / c7051d2 ("validation annotations should be
different from training annotations"): no validation directive is a training directive, so the training lists
are kept whole and the validation directives are the CALVIN test set.

Splits in CALVIN D (``limt_lerobot.tasks.registry.calvin_instructions_of``): ``train`` CALVIN's training directives, ``test`` its validation
directive, ``dev`` this project's development wordings (in none of CALVIN's lists), ``val`` the first of them,
as in the play table.
"""

from __future__ import annotations

from limt_lerobot.tasks.instruction_text import normalize_instruction

CALVIN_TRAIN: dict[str, tuple[str, ...]] = {
    "open_drawer": (
        "grasp the drawer handle, then open it",
        "grasp the drawer handle and open it",
        "grasp the handle of the drawer, then open it",
        "grasp the handle of the drawer and open it",
        "open the drawer",
        "go open the drawer",
        "pull the handle of the drawer",
        "pull the drawer",
        "open the cabinet drawer",
    ),
    "close_drawer": (
        "grasp the drawer handle, then close it",
        "grasp the drawer handle and close it",
        "grasp the handle of the drawer, then close it",
        "grasp the handle of the drawer and close it",
        "close the drawer",
        "go close the drawer",
        "push the handle of the drawer",
        "push the drawer",
        "close the cabinet drawer",
    ),
    "move_slider_left": (
        "grasp the door handle, then slide the door to the left",
        "grasp the door handle, then move the door to the left",
        "grasp the door handle and slide the door to the left",
        "grasp the door handle and move the door to the left",
        "move the door all the way to the left",
        "slide the door all the way to the left",
        "move the door to the left",
        "slide the door to the left",
        "push the door to the left",
        "move the door to the left side",
        "slide the door to the left side",
        "push the door to the left side",
        "slide the door to the left, then let it go",
        "move the door all the way to the left and let go",
        "move the sliding door to the left",
        "push the sliding door to the left",
    ),
    "move_slider_right": (
        "grasp the door handle, then slide the door to the right",
        "grasp the door handle, then move the door to the right",
        "grasp the door handle and slide the door to the right",
        "grasp the door handle and move the door to the right",
        "move the door all the way to the right",
        "slide the door all the way to the right",
        "move the door to the right",
        "slide the door to the right",
        "push the door to the right",
        "move the door to the right side",
        "slide the door to the right side",
        "push the door to the right side",
        "slide the door to the right, then let it go",
        "move the door all the way to the right and let go",
        "move the sliding door to the right",
        "push the sliding door to the right",
    ),
    "turn_on_lightbulb": (
        "turn on the light bulb",
        "turn on the yellow light",
        "turn on the yellow lamp",
        "move up the switch",
        "push the switch upwards",
        "slide up the switch",
        "move the light switch to turn on the light bulb",
        "toggle the light switch to turn on the light bulb",
        "move the light switch to turn on the yellow light",
        "toggle the light switch to turn on the yellow light",
    ),
    "turn_off_lightbulb": (
        "turn off the light bulb",
        "turn off the yellow light",
        "turn off the yellow lamp",
        "move down the switch",
        "push the switch downwards",
        "slide down the switch",
        "move the light switch to turn off the light bulb",
        "toggle the light switch to turn off the light bulb",
        "move the light switch to turn off the yellow light",
        "toggle the light switch to turn off the yellow light",
    ),
    "turn_on_led": (
        "turn on the led light",
        "turn on the led",
        "turn on the led lamp",
        "turn on the green light",
        "turn on the green lamp",
        "push down the button to turn on the led light",
        "push down the button to turn on the led",
        "push down the button to turn on the green light",
        "push the button to turn on the led light",
        "push the button to turn on the led",
        "push the button to turn on the green light",
        "toggle the button to turn on the led light",
        "toggle the button to turn on the led",
        "toggle the button to turn on the green light",
    ),
    "turn_off_led": (
        "turn off the led light",
        "turn off the led",
        "turn off the led lamp",
        "turn off the green light",
        "turn off the green lamp",
        "push down the button to turn off the led light",
        "push down the button to turn off the led",
        "push down the button to turn off the green light",
        "push the button to turn off the led light",
        "push the button to turn off the led",
        "push the button to turn off the green light",
        "toggle the button to turn off the led light",
        "toggle the button to turn off the led",
        "toggle the button to turn off the green light",
    ),
}

CALVIN_COMMIT = "c7051d29b79f91c96677453d97e6f3fd03db52aa"  # mees/calvin, the validation file's last change

CALVIN_VALIDATION: dict[str, str] = {
    "open_drawer": "pull the handle to open the drawer",
    "close_drawer": "push the handle to close the drawer",
    "move_slider_left": "push the sliding door to the left side",
    "move_slider_right": "push the sliding door to the right side",
    "turn_on_lightbulb": "use the switch to turn on the light bulb",
    "turn_off_lightbulb": "use the switch to turn off the light bulb",
    "turn_on_led": "press the button to turn on the led light",
    "turn_off_led": "press the button to turn off the led light",
}


def train_instructions(task: str) -> tuple[str, ...]:
    """CALVIN's training directives of ``task``, whole (none of them is its validation directive)."""
    if task not in CALVIN_TRAIN:
        raise ValueError(f"no CALVIN instructions for task {task!r}; known: {', '.join(CALVIN_TRAIN)}")
    return CALVIN_TRAIN[task]


def val_instruction(task: str) -> str:
    """CALVIN's validation directive of ``task`` (new_playtable_validation.yaml)."""
    if task not in CALVIN_VALIDATION:
        raise ValueError(f"no CALVIN instructions for task {task!r}; known: {', '.join(CALVIN_VALIDATION)}")
    return CALVIN_VALIDATION[task]


def task_of(text: str) -> str | None:
    """The task whose CALVIN directive (training or validation) ``text`` is, after normalisation, else None."""
    if not _BY_TEXT:
        for task, texts in CALVIN_TRAIN.items():
            _BY_TEXT.update({normalize_instruction(t): task for t in (*texts, CALVIN_VALIDATION[task])})
    return _BY_TEXT.get(normalize_instruction(text))


_BY_TEXT: dict[str, str] = {}  # normalised directive -> task, built on first use
