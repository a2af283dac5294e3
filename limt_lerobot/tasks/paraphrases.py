"""This project's own instructions for the play-table tasks (paraphrases written here, not CALVIN's strings).

* ``FIXTURE_INSTRUCTIONS``: per drawer, slider, lightbulb and LED task, (training paraphrases, validation
  instruction);
* ``block_push_instructions``: the same pair for pushing one block to one side;
* ``EVALUATION_INSTRUCTIONS``: per target task, (more development instructions, test instructions).

The validation instruction of each task appears in no training list. The task registry
(``limt_lerobot.tasks.registry``) attaches them to its tasks and serves them by split.
"""

from __future__ import annotations

FIXTURE_INSTRUCTIONS: dict[str, tuple[tuple[str, ...], str]] = {
    "open_drawer": (
        (
            "open the drawer",
            "pull the drawer out",
            "slide the drawer open",
            "grab the drawer handle and pull",
            "pull open the drawer under the desk",
            "get the drawer open",
            "draw the drawer towards you",
            "pull on the handle of the drawer",
            "make the drawer open",
            "extend the drawer",
            "tug the drawer open",
            "open up the drawer below the table top",
        ),
        "pull the lower drawer out until it is open",
    ),
    "close_drawer": (
        (
            "close the drawer",
            "push the drawer in",
            "slide the drawer shut",
            "shut the drawer",
            "push the drawer back closed",
            "get the drawer closed",
            "press the drawer into the desk",
            "push on the drawer handle to close it",
            "make the drawer close",
            "retract the drawer",
            "shove the drawer shut",
            "close up the drawer below the table top",
        ),
        "push the open drawer back into the desk",
    ),
    "move_slider_left": (
        (
            "move the slider to the left",
            "slide the door to the left",
            "push the sliding door left",
            "shift the sliding panel to the left",
            "move the sliding door leftwards",
            "drag the slider over to the left",
            "slide the cabinet door to the left side",
            "push the slider towards the left",
            "open the sliding door by moving it left",
            "move the door of the cabinet left",
            "shove the slider left",
            "take the sliding door to the left end",
        ),
        "nudge the cupboard's sliding panel over to the left",
    ),
    "move_slider_right": (
        (
            "move the slider to the right",
            "slide the door to the right",
            "push the sliding door right",
            "shift the sliding panel to the right",
            "move the sliding door rightwards",
            "drag the slider over to the right",
            "slide the cabinet door to the right side",
            "push the slider towards the right",
            "move the sliding door by pushing it right",
            "move the door of the cabinet right",
            "shove the slider right",
            "take the sliding door to the right end",
        ),
        "nudge the cupboard's sliding panel over to the right",
    ),
    "turn_on_lightbulb": (
        (
            "turn on the lightbulb",
            "switch the lightbulb on",
            "flip the switch up to light the bulb",
            "make the lightbulb glow",
            "push the switch up",
            "light up the yellow bulb",
            "turn the lamp on with the switch",
            "raise the switch so the bulb turns on",
            "switch on the yellow light",
            "move the lever up to turn on the light",
            "get the lightbulb to shine",
            "use the lever to light the lamp",
        ),
        "lift the little lever so that the yellow lamp comes on",
    ),
    "turn_off_lightbulb": (
        (
            "turn off the lightbulb",
            "switch the lightbulb off",
            "flip the switch down to darken the bulb",
            "make the lightbulb go dark",
            "push the switch down",
            "put out the yellow bulb",
            "turn the lamp off with the switch",
            "lower the switch so the bulb turns off",
            "switch off the yellow light",
            "move the lever down to turn off the light",
            "stop the lightbulb from shining",
            "use the lever to put the lamp out",
        ),
        "drop the little lever so that the yellow lamp goes out",
    ),
    "turn_on_led": (
        (
            "turn on the led",
            "press the button to switch the green light on",
            "push the button",
            "light up the green led",
            "make the green light come on",
            "press down on the button",
            "switch on the green lamp",
            "hit the button to turn on the led",
            "turn the green light on",
            "activate the led with the button",
            "tap the button so the green light glows",
            "push the button down to light the led",
        ),
        "give the round push-button a press so the green diode lights up",
    ),
    "turn_off_led": (
        (
            "turn off the led",
            "press the button to switch the green light off",
            "push the button again",
            "darken the green led",
            "make the green light go out",
            "press down on the button to turn the light off",
            "switch off the green lamp",
            "hit the button to turn off the led",
            "turn the green light off",
            "deactivate the led with the button",
            "tap the button so the green light stops glowing",
            "push the button down to put out the led",
        ),
        "give the round push-button a press so the green diode goes dark",
    ),
}


def block_push_instructions(color: str, side: str) -> tuple[tuple[str, ...], str]:
    """(training paraphrases, validation instruction) of pushing the ``color`` block to the ``side``."""
    train = (
        f"push the {color} block to the {side}",
        f"slide the {color} block {side}",
        f"move the {color} block to the {side}",
        f"nudge the {color} block towards the {side}",
        f"shove the {color} block {side}wards",
        f"push the {color} cube to the {side}",
        f"slide the {color} cube over to the {side}",
        f"move the {color} brick {side}",
        f"push the {color} object to the {side} side",
        f"sweep the {color} block to the {side}",
        f"drag the {color} block {side} along the table",
        f"shift the {color} block a bit to the {side}",
    )
    return train, f"give the {color} box a shove in the {side} direction without lifting it"


# Per target task: (more development instructions, test instructions). The test instructions were written
# on 2026-12-18, before any method was evaluated on them; nothing may be tuned on them.
EVALUATION_INSTRUCTIONS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "open_drawer": (
        ("draw the drawer out towards you",),
        ("haul the drawer out of the desk", "get the drawer open by pulling its handle"),
    ),
    "close_drawer": (
        ("slide the drawer back until it is closed",),
        ("tuck the drawer back under the table top", "press the drawer shut against the desk"),
    ),
    "move_slider_left": (
        ("glide the sliding door towards the left side",),
        ("drag the cabinet's sliding door leftwards", "send the sliding panel all the way left"),
    ),
    "move_slider_right": (
        ("glide the sliding door towards the right side",),
        ("drag the cabinet's sliding door rightwards", "send the sliding panel all the way right"),
    ),
    "turn_on_lightbulb": (
        ("flick the switch upwards to light the lamp",),
        ("raise the toggle to make the yellow bulb shine", "get the yellow lamp burning"),
    ),
    "turn_on_led": (
        ("press the push-button to make the green light shine",),
        ("push down the round button to light the green lamp", "make the little green light turn on"),
    ),
}
