"""`cyberloc localize`'s keyframe policy flags: parsed, checked by TrackingConfig, given to the pnp node."""
from __future__ import annotations

import argparse

import pytest

from cyberloc_ros.commands import localize
from cyberloc_ros.runtime import LocalizeConfig
from cyberloc_ros.runtime.localize import node_params
from cyberloc_ros.tracking import TrackingConfig


def _parse(*flags: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="cyberloc localize")
    localize.add_arguments(parser)
    return parser.parse_args(["--maps", "m", "--bag", "b", "--out", "o", *flags])


def _params(args: argparse.Namespace) -> dict[str, dict[str, object]]:
    return node_params(localize.config_from_args(args))


def test_the_run_configs_keyframe_defaults_are_the_tracking_configs() -> None:
    run, track = LocalizeConfig(maps=(), bag="b", out="o"), TrackingConfig()
    assert (run.keyframe_interval_s, run.keyframe_distance_m, run.keyframe_rotation_deg,
            run.keyframe_min_track_fraction) == (track.keyframe_interval_s, track.keyframe_distance_m,
                                                 track.keyframe_rotation_deg, track.keyframe_min_track_fraction)


def test_keyframe_flags_default_to_the_tracking_config_and_reach_the_pnp_node_as_its_parameters() -> None:
    defaults = TrackingConfig()
    params = _params(_parse())
    assert params["/**"]["keyframe_interval_s"] == defaults.keyframe_interval_s
    assert {k: params["/cyberloc_pnp"][k] for k in ("keyframe_distance_m", "keyframe_rotation_deg",
                                                    "keyframe_min_track_fraction")} == {
        "keyframe_distance_m": defaults.keyframe_distance_m, "keyframe_rotation_deg": defaults.keyframe_rotation_deg,
        "keyframe_min_track_fraction": defaults.keyframe_min_track_fraction}
    params = _params(_parse("--keyframe-distance", "12", "--keyframe-rotation", "0", "--keyframe-min-tracks",
                                     "0.25", "--keyframe-max-interval", "3"))
    assert params["/cyberloc_pnp"]["keyframe_distance_m"] == 12.0
    assert params["/cyberloc_pnp"]["keyframe_rotation_deg"] == 0.0  # 0: that trigger off
    assert params["/cyberloc_pnp"]["keyframe_min_track_fraction"] == 0.25
    assert params["/**"]["keyframe_interval_s"] == 3.0
    assert _params(_parse("--keyframe-interval", "0.5"))["/**"]["keyframe_interval_s"] == 0.5  # old name
    assert "keyframe_distance_m" not in _params(_parse("--no-tracking"))["/cyberloc_pnp"]


@pytest.mark.parametrize("flag,value,field", [("--keyframe-distance", "-3", "keyframe_distance_m"),
                                              ("--keyframe-rotation", "nan", "keyframe_rotation_deg"),
                                              ("--keyframe-min-tracks", "1.2", "keyframe_min_track_fraction"),
                                              ("--keyframe-interval", "-1", "keyframe_interval_s"),
                                              ("--keyframe-distance", "far", "could not convert")])
def test_a_bad_keyframe_flag_is_a_usage_error_naming_the_field(flag: str, value: str, field: str,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        _parse(flag, value)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert flag in err and field in err, err
