"""`python -m firmware_app protocol --short`: the CI variant of the thesis protocol."""

from __future__ import annotations

import json

from skyline_gimbal.cli import main


def test_protocol_short_writes_the_table_and_the_checks(tmp_path, capsys):
    out = tmp_path / "proto"
    assert main(["protocol", "--out", str(out), "--short", "--only", "roll_test01"]) == 0
    md = (out / "protocol.md").read_text()
    assert "SHORT" in md and "| roll_test01 |" in md and "0.0090" in md  # thesis beside ours
    res = json.loads((out / "protocol.json").read_text())
    row = res["sequences"]["roll_test01"]
    assert row["imu"] is not None and row["fusion"] is not None
    assert set(res["checks"]["roll_test01"]) == {"fusion_half_thesis", "fusion_le_each_cue"}
    rep = json.loads((out / "roll_test01.json").read_text())
    assert rep["duration_s"] < 21 and (out / "roll_test01.mcap").exists()
    assert "| roll_test01 |" in capsys.readouterr().out


def test_an_unknown_run_name_is_refused_before_anything_runs(tmp_path, capsys):
    out = tmp_path / "proto"
    assert main(["protocol", "--out", str(out), "--only", "roll_test01", "rol_test02"]) == 2
    assert "unknown protocol run ['rol_test02']" in capsys.readouterr().err
    assert not out.exists()  # it ran nothing (it used to run nothing and exit 0)
