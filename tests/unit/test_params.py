import dataclasses
import subprocess
import sys

import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_app.app import build_param_table, param_groups
from firmware_app.params import ConfigError, Param, ParamError, ParamGroup, ParamTable


def _run_cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "firmware_app", *args], capture_output=True, text=True
    )


@pytest.mark.parametrize(
    "toml, message",
    [
        ("CTL_NOPE = 1\n", "unknown parameter 'CTL_NOPE'"),
        ('[CTL]\nRLL_P = "high"\n', "CTL_RLL_P='high' has the wrong type: expected float"),
        ("[SRV]\nROLL_ID = 1.5\n", "SRV_ROLL_ID=1.5 has the wrong type: expected int"),
        ("CTL_SLEW = 1000.0\n", "CTL_SLEW=1000.0 is out of range [0.1, 20] rad/s"),
        ("[NOPE]\nX = 1\n", "unknown parameter group [NOPE]"),
        ("CTL_SLEW = = 3\n", "not valid TOML"),
    ],
)
def test_bad_config_gives_specific_message_and_exit_2(tmp_path, toml, message):
    p = tmp_path / "bad.toml"
    p.write_text(toml)
    with pytest.raises(ConfigError) as ei:
        build_param_table().load_toml(p)
    assert any(message in prob for prob in ei.value.problems)
    r = _run_cli("params", "--params", str(p))
    assert r.returncode == 2
    assert message in r.stderr and "Traceback" not in r.stderr


def test_every_problem_is_reported_and_nothing_applied(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("CTL_SLEW = 2.0\nCTL_NOPE = 1\nCTL_RLL_P = -1.0\n")
    t = build_param_table()
    with pytest.raises(ConfigError) as ei:
        t.load_toml(p)
    assert len(ei.value.problems) == 2
    assert t.get("CTL_SLEW") == 4.0  # the good line was not applied either


def test_good_config_applies_both_layouts(tmp_path):
    p = tmp_path / "ok.toml"
    p.write_text("CTL_SLEW = 2.5\n[AHRS]\nBETA = 0.1\n")
    t = build_param_table()
    events = t.load_toml(p)
    assert {e.name for e in events} == {"CTL_SLEW", "AHRS_BETA"}
    assert t.snapshot("AHRS_").beta == 0.1 and t.snapshot("CTL_").slew == 2.5


def test_markdown_lists_every_parameter_with_units_and_range():
    r = _run_cli("params", "--markdown")
    assert r.returncode == 0
    t = build_param_table()
    rows = [ln for ln in r.stdout.splitlines() if ln.startswith("| ") and "`" in ln]
    assert len(rows) == len(t)
    for name in t.names():
        spec = t.spec(name)
        row = next(ln for ln in rows if f"`{name}`" in ln)
        if spec.units:
            assert f"| {spec.units} |" in row
        if spec.range:
            assert "…" in row


def test_names_short_unique_and_indices_stable():
    t1, t2 = build_param_table(), build_param_table()
    assert t1.names() == t2.names()
    assert all(len(n) <= 16 for n in t1.names())
    assert [t1.index(n) for n in t1.names()] == list(range(len(t1)))
    assert t1.mavlink_type("CTL_SLEW") == 9 and t1.mavlink_type("SRV_ROLL_ID") == 6
    with pytest.raises(ValueError, match="longer than 16"):
        ParamTable([ParamGroup("X_", [Param("A_VERY_LONG_NAME", int, 1)])])
    with pytest.raises(ParamError):
        ParamTable([ParamGroup("X_", [Param("A", int, 5, range=(0, 1))])])


def test_changes_apply_only_at_tick_boundary_and_snapshots_are_frozen():
    t = build_param_table()
    snap = t.snapshot("CTL_")
    t.request_set("CTL_SLEW", 1.0, "mavlink")
    assert t.get("CTL_SLEW") == 4.0 and t.snapshot("CTL_") is snap
    events = t.apply_pending(123)
    assert events[0].name == "CTL_SLEW" and events[0].old == 4.0 and events[0].new == 1.0
    assert events[0].t_ns == 123 and t.snapshot("CTL_").slew == 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        t.snapshot("CTL_").slew = 3.0
    with pytest.raises(ParamError, match="out of range"):
        t.request_set("CTL_SLEW", 99.0, "mavlink")


def _all_params():
    return [(g.prefix + p.name, p) for g in param_groups() for p in g.params]


@given(st.sampled_from(_all_params()), st.floats(allow_nan=True, allow_infinity=True))
def test_validation_accepts_exactly_the_declared_range(item, value):
    name, spec = item
    t = build_param_table()
    lo, hi = spec.range if spec.range else (-float("inf"), float("inf"))
    if spec.type is bool:
        ok = value in (0.0, 1.0)
    elif spec.type is int:
        ok = (
            value == value
            and abs(value) != float("inf")
            and float(value).is_integer()
            and lo <= value <= hi
        )
    else:
        ok = value == value and abs(value) != float("inf") and lo <= value <= hi
    if ok:
        t.validate(name, value)
    else:
        with pytest.raises(ParamError):
            t.validate(name, value)


def test_save_toml_round_trip(tmp_path):
    t = build_param_table()
    t.set_now("CTL_SLEW", 3.0, "test")
    p = tmp_path / "saved.toml"
    t.save_toml(p)
    t2 = build_param_table()
    t2.load_toml(p)
    assert t2.get("CTL_SLEW") == 3.0
