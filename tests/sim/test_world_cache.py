"""The world cache is shared by every process on the machine: processes that build the
same world at once (a campaign's workers) each see whole files, never a half-written one."""

from __future__ import annotations

import multiprocessing as mp
from pathlib import Path


def _build(cache: str, barrier, out) -> None:
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco

    from skyline_sim.scenario import load_scenario
    from skyline_sim.terrain import build_scene

    world = load_scenario("gentle").world
    barrier.wait()
    try:
        scene, _, _ = build_scene(world, Path(cache))
        mujoco.MjModel.from_xml_path(str(scene))  # parses the XML and loads both textures
        out.put("ok")
    except Exception as e:  # reported to the test, which fails with it
        out.put(f"{type(e).__name__}: {e}")


def test_concurrent_builds_of_one_world_all_load(tmp_path):
    ctx = mp.get_context("spawn")
    n = 4
    barrier, out = ctx.Barrier(n), ctx.Queue()
    procs = [ctx.Process(target=_build, args=(str(tmp_path), barrier, out)) for _ in range(n)]
    for p in procs:
        p.start()
    results = [out.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(10)
    assert results == ["ok"] * n, results
    leftovers = [p.name for p in tmp_path.rglob(".*")]
    assert not leftovers, leftovers  # no temporary file left behind
