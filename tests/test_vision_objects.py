"""Object names from the instruction: the lexicon and the parser of a VLM's answer."""

import pytest

from dppipe.errors import ConfigError
from dppipe.vision.objects import Lexicon, lexicon_names, parse_name_list


@pytest.mark.parametrize(
    "instruction, expected",
    [
        ("Pick the bottle and place it into the container.", ["bottle", "container"]),
        ("Spray the plant with the spray bottle", ["spray bottle", "plant"]),  # tool first, multi-word name
        ("Pick up the spray bottle.", ["spray bottle"]),  # not also a "bottle"
        ("put the tennis ball in the bowl next to the red cube", ["tennis ball", "bowl", "cube"]),
        ("brush the beans into the container", ["beans", "container"]),  # "brush" here is a verb
        ("Use the brush to sweep the beans onto the dustpan", ["brush", "beans", "dustpan"]),
        ("place the small red apple on top of the plate", ["apple", "plate"]),
        ("Open the drawer", ["drawer"]),
        ("grab the mug", ["cup"]),  # synonyms map to one canonical name
    ],
)
def test_lexicon_names_target_first(instruction, expected):
    assert lexicon_names(instruction) == expected


def test_at_most_four_and_the_destination_is_kept():
    names = lexicon_names("pick the mug, the banana, the apple and the orange and put them in the basket")
    assert len(names) == 4
    assert names[0] == "cup" and names[-1] == "basket"


def test_lexicon_extension_adds_multiword_names_without_touching_the_default():
    lex = Lexicon().extend({"Watering Can": ["sprinkler can"]})
    assert lex.find("water the plant with the sprinkler can") == ["watering can", "plant"]
    assert Lexicon().find("water the plant with the sprinkler can") == ["can", "plant"]
    with pytest.raises(ConfigError, match="has no letters"):
        Lexicon().extend({"!!": []})


def test_no_known_noun_gives_nothing():
    assert lexicon_names("wave hello") == []


@pytest.mark.parametrize(
    "text, expected",
    [
        ('["spray bottle", "plant"]', ["spray bottle", "plant"]),
        ('```json\n["The Spray Bottle", "plant"]\n```', ["spray bottle", "plant"]),
        ("Sure! ['cup', 'bowl']", ["cup", "bowl"]),
        ('[{"name": "cup"}, {"name": "bowl"}]', ["cup", "bowl"]),
        ('The objects are "cup" and "bowl".', ["cup", "bowl"]),
        ("objects: cup, bowl and spoon", ["cup", "bowl", "spoon"]),
        ('["cup", "bowl", "cup", "spoon", "fork", "knife"]', ["cup", "bowl", "spoon", "fork"]),
        ("", []),
    ],
)
def test_parse_name_list_is_robust(text, expected):
    assert parse_name_list(text) == expected
