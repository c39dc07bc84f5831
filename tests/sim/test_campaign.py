"""Campaigns on a real local Ray cluster (2 CPUs): a 4-task campaign, its cache, a run's
equality with the same run done alone, and a worker killed mid-campaign."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest

from skyline_sim.campaign.engine import run_campaign
from skyline_sim.campaign.report import write_outputs
from skyline_sim.campaign.spec import CampaignError, parse_campaign

ray = pytest.importorskip("ray")


def _campaign(duration_s: float):
    return parse_campaign(
        {
            "campaign": {
                "name": "t",
                "scenarios": ["gentle", "hover"],
                "seeds": [1, 2],
                "duration_s": duration_s,
            },
            "variant": [{"name": "nocam", "scenario": {"camera.enabled": False}}],
            "metric": [
                {"name": "imu_roll", "path": "estimation.imu.roll_rmse_rad"},
                {"name": "stab_pitch", "path": "stabilization.pitch_rms_rad"},
            ],
            "goal": [{"metric": "stab_pitch", "stat": "p90", "max": 0.05}],
        },
        "test campaign",
    )


@pytest.fixture(scope="module")
def cluster():
    os.environ.setdefault("MUJOCO_GL", "egl")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def test_four_tasks_on_two_cpus_cached_and_equal_to_a_run_alone(cluster, tmp_path):
    from skyline_sim.hil import run_scenario
    from skyline_sim.logdigest import digest_log
    from skyline_sim.scenario import parse_scenario

    camp = _campaign(2.0)
    seen = []
    recs = run_campaign(camp, tmp_path, progress=lambda p: seen.append((p.done, p.cached)))
    assert len(recs) == 4 and all(r["ok"] for r in recs), [r.get("error") for r in recs]
    assert len({r["pid"] for r in recs}) >= 1 and seen[-1] == (4, 0)
    summary = write_outputs(camp, recs, tmp_path, "skyline-gimbal campaign t", "test", "today")
    md = (tmp_path / "campaign.md").read_text()
    assert "| gentle |" in md and "| hover |" in md and "## Goals" in md
    assert all(g["stats"]["imu_roll"]["n"] == 2 for g in summary["groups"])
    assert (tmp_path / "box_imu_roll.png").stat().st_size > 1000
    assert json.loads((tmp_path / "campaign.json").read_text())["runs"][0]["ok"]
    # The same run alone, in this process: the same log records, byte for byte.
    spec = camp.runs[1]
    alone = tmp_path / "alone.mcap"
    run_scenario(parse_scenario(spec.scenario_data, spec.source), None, alone, seed=spec.seed)
    assert recs[1]["digests"] == digest_log(alone)
    # A rerun with nothing changed does no work: every run comes from the cache.
    seen.clear()
    again = run_campaign(camp, tmp_path, progress=lambda p: seen.append((p.done, p.cached)))
    assert seen == [(4, 4)]
    assert [r["digest"] for r in again] == [r["digest"] for r in recs]


def test_a_worker_killed_mid_campaign_is_retried_and_the_table_is_complete(cluster, tmp_path):
    camp = _campaign(8.0)
    ref = run_campaign(camp, tmp_path / "undisturbed")
    pids = tmp_path / "pids"
    pids.mkdir()
    killed: list[int] = []

    def killer() -> None:
        t_end = time.monotonic() + 120
        while not killed and time.monotonic() < t_end:
            for f in pids.iterdir():
                pid = int(f.read_text() or 0)
                if pid:
                    time.sleep(0.3)  # mid-run
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
                    return
            time.sleep(0.01)

    th = threading.Thread(target=killer, daemon=True)
    th.start()
    got = run_campaign(camp, tmp_path / "disturbed", pid_dir=str(pids))
    th.join(5)
    assert killed, "no worker was killed"
    assert all(r["ok"] for r in got) and killed[0] not in {r["pid"] for r in got}
    assert [r["digest"] for r in got] == [r["digest"] for r in ref]
    a = write_outputs(camp, ref, tmp_path / "undisturbed", "c", "m", "d")
    b = write_outputs(camp, got, tmp_path / "disturbed", "c", "m", "d")
    assert a == b


def test_a_run_that_raises_is_a_failed_row_not_a_stopped_campaign(cluster, tmp_path):
    camp = _campaign(1.0)
    bad = camp.runs[0]
    object.__setattr__(bad, "params", {"PF_N": "many"})  # refused when the run starts
    recs = run_campaign(camp, tmp_path)
    assert not recs[0]["ok"] and "PF_N" in recs[0]["error"] and recs[0]["traceback"]
    assert all(r["ok"] for r in recs[1:])
    md = write_outputs(camp, recs, tmp_path, "c", "m", "d")
    assert md["groups"][0]["failed"] == 1
    assert any(not g["passed"] and "failed" in g["why"] for g in md["goals"])


@pytest.mark.parametrize(
    "bad, msg",
    [
        ({"campaign": {"scenarios": ["nope"]}, "metric": [{"name": "a", "path": "b"}]}, "nope"),
        ({"campaign": {"scenarios": ["gentle"], "seeds": 0}}, "seeds"),
        ({"campaign": {"scenarios": ["gentle"]}}, "no [[metric]]"),
        (
            {
                "campaign": {"scenarios": ["gentle"]},
                "metric": [{"name": "a", "path": "b"}],
                "variant": [{"name": "v", "params": {"NO_SUCH": 1}}],
            },
            "NO_SUCH",
        ),
        (
            {
                "campaign": {"scenarios": ["gentle"]},
                "metric": [{"name": "a", "path": "b"}],
                "variant": [{"name": "v", "scenario": {"world.bogus": 1}}],
            },
            "bogus",
        ),
        ({"campaign": {"faults": ["no_such_fault"]}}, "no_such_fault"),
    ],
)
def test_a_bad_campaign_file_is_refused_before_anything_runs(bad, msg):
    with pytest.raises(CampaignError, match=msg.replace("[", r"\[")):
        parse_campaign(bad, "bad.toml")


def test_the_cli_refuses_a_bad_campaign_with_exit_2(tmp_path, capsys):
    from skyline_gimbal.cli import main

    p = Path(tmp_path / "c.toml")
    p.write_text('[campaign]\nscenarios = ["gentle"]\nseeds = "ten"\n')
    assert main(["campaign", str(p), "--out", str(tmp_path / "o")]) == 2
    assert "seeds" in capsys.readouterr().err


def test_the_cli_refuses_an_unknown_variant_with_exit_2(tmp_path, capsys):
    """--variants names variants of the campaign; a name it lacks is refused before
    anything runs, with the names it has."""
    from skyline_gimbal.cli import main

    out = tmp_path / "o"
    assert main(["campaign", "level_field", "--out", str(out), "--variants", "fieldd"]) == 2
    err = capsys.readouterr().err
    assert "fieldd" in err and "field_calibrated" in err
    assert not out.exists()


def test_a_variants_parameter_wins_over_the_scenarios_own():
    """turning_cruise sets AHRS_CRUISE_V = 25 in its [params]; a variant at 22.5 must run
    at 22.5 (run_scenario applies the scenario's [params] last), other values kept."""
    from dataclasses import asdict

    from skyline_sim.campaign.task import scenario_and_table

    camp = parse_campaign(
        {
            "campaign": {"name": "t", "scenarios": ["turning_cruise"], "seeds": 1},
            "variant": [{"name": "low", "params": {"AHRS_CRUISE_V": 22.5}}],
            "metric": [{"name": "lvl", "path": "stabilization.max_rms_rad"}],
        },
        "test campaign",
    )
    sc, table = scenario_and_table(asdict(camp.runs[0]))
    params = dict(sc.params)
    assert params["AHRS_CRUISE_V"] == 22.5 and params["FUS_IMU_VMAX"] == 25.0
    assert table.get("AHRS_CRUISE_V") == 22.5
