"""The scene's readers keep what one table says out of the others."""

import tomllib

from saar_mj.scenario import PAPER_SCENE, parse_scene


def test_naming_followers_in_the_wind_keeps_the_scene_name():
    """physics.wind.followers names followers; the scene's own name is [scene].name."""
    with open(PAPER_SCENE, "rb") as fh:
        data = tomllib.load(fh)
    data["physics"]["wind"] = {"force": [0.1, 0.0, 0.0], "start": 0.5, "end": 1.5, "followers": ["2", "3"]}
    sc = parse_scene(data, PAPER_SCENE)
    assert sc.physics.wind.followers == ("2", "3")
    assert sc.name == "paper"


def test_physics_start_is_read_and_a_bad_one_named():
    """physics.start: "reference" (the default), "hover" or "safe"; anything else is an error naming the field."""
    import pytest

    from saar_mj.errors import InputError

    with open(PAPER_SCENE, "rb") as fh:
        data = tomllib.load(fh)
    assert parse_scene(data, PAPER_SCENE).physics.start == "reference"
    data["physics"]["start"] = "hover"
    assert parse_scene(data, PAPER_SCENE).physics.start == "hover"
    data["physics"]["start"] = "safe"
    assert parse_scene(data, PAPER_SCENE).physics.start == "safe"
    data["physics"]["start"] = "flying"
    with pytest.raises(InputError, match="physics.start"):
        parse_scene(data, PAPER_SCENE)
