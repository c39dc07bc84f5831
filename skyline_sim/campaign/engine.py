"""Running a campaign: each run one Ray task, results cached on the driver's disk.

The cache (`DIR/cache/KEY.json`) is keyed by what determines a run: the scenario's tables
after the overrides, the seed, the parameters, the fault case and the code version (a
hash of the firmware's and the simulator's sources and the shipped model). A rerun with
nothing changed runs nothing. Only the driver writes the cache, each file atomically
(written beside, then renamed), so Ctrl-C or a dead worker never leaves half a result.

Ray: a local cluster with one worker per core by default, or `--address auto|HOST:PORT`
to join one (docs/campaigns.md). A task whose worker dies is retried by Ray
(`max_retries`); a run that raises comes back as a failed result with its traceback.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from firmware_app.clock import perf_ns
from skyline_sim.campaign.spec import Campaign, RunSpec

MAX_RETRIES = 3  # a task whose worker died is run again this many times at most
CODE_DIRS = ("firmware_app", "skyline_sim", "skyline_common")


def code_version(root: Path | None = None) -> str:
    """A hash of the sources and the shipped model a run depends on: any change to them
    is a new code version, and every cached result of the old one is stale."""
    root = root or Path(__file__).resolve().parents[2]
    h = hashlib.sha256()
    for d in CODE_DIRS:
        for p in sorted((root / d).rglob("*")):
            if p.is_file() and p.suffix in (".py", ".toml", ".xml", ".onnx", ".json"):
                if "__pycache__" in p.parts or "campaigns" in p.parts:
                    continue
                h.update(str(p.relative_to(root)).encode())
                h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()[:16]


@dataclass
class Progress:
    total: int
    cached: int = 0
    done: int = 0
    failed: int = 0
    running: int = 0
    t0_ns: int = 0

    def line(self) -> str:
        finished = self.done + self.failed
        fresh = finished - self.cached
        todo = self.total - finished
        el = (perf_ns() - self.t0_ns) * 1e-9
        eta = f"{el / fresh * todo:.0f} s" if fresh > 0 and todo else ("0 s" if not todo else "?")
        width = 24
        fill = int(width * finished / max(self.total, 1))
        bar = "#" * fill + "-" * (width - fill)
        return (
            f"[{bar}] {finished}/{self.total}: {self.done} done ({self.cached} cached), "
            f"{self.running} running, {self.failed} failed, ETA {eta}"
        )


class Cache:
    def __init__(self, out: Path) -> None:
        self.dir = out / "cache"
        self.dir.mkdir(parents=True, exist_ok=True)

    def get(self, key: str) -> dict | None:
        p = self.dir / f"{key}.json"
        if not p.exists():
            return None
        try:
            return json.loads(p.read_text())
        except (json.JSONDecodeError, OSError):
            return None  # unreadable: run it again (never a half-written one: see put)

    def put(self, key: str, rec: dict) -> None:
        tmp = self.dir / f".{key}.{os.getpid()}.tmp"
        tmp.write_text(json.dumps(rec, default=str))
        os.replace(tmp, self.dir / f"{key}.json")


def run_campaign(
    camp: Campaign,
    out: Path,
    address: str | None = None,
    num_cpus: int | None = None,
    progress: Callable[[Progress], None] | None = None,
    retry_failed: bool = False,
    pid_dir: str | None = None,
    keep_logs: bool = False,
) -> list[dict]:
    """Every run's record (cached or fresh), in the campaign's order."""
    out.mkdir(parents=True, exist_ok=True)
    cache = Cache(out)
    version = code_version()
    keys = [r.key(version) for r in camp.runs]
    records: dict[str, dict] = {}
    todo: list[tuple[str, RunSpec]] = []
    prog = Progress(total=len(keys), t0_ns=perf_ns())
    for k, r in zip(keys, camp.runs):
        if k in records:
            continue
        rec = cache.get(k)
        if rec is not None and (rec.get("ok") or not retry_failed):
            records[k] = rec
            prog.cached += 1
            prog.done += rec.get("ok", False)
            prog.failed += not rec.get("ok", False)
        elif all(k != t[0] for t in todo):
            todo.append((k, r))
    if todo:
        _run_on_ray(todo, cache, records, prog, progress, address, num_cpus, pid_dir,
                    out if keep_logs else None, version)  # fmt: skip
    elif progress is not None:
        progress(prog)
    return [dict(records[k], key=k) for k in keys]


def _run_on_ray(todo, cache, records, prog, progress, address, num_cpus, pid_dir, log_dir,
                version) -> None:  # fmt: skip
    import ray

    from skyline_sim.campaign.task import run_task

    started_here = False
    if not ray.is_initialized():
        kw = {"include_dashboard": False, "log_to_driver": False}
        if address:
            ray.init(address=address, **kw)
        else:
            ray.init(num_cpus=num_cpus or os.cpu_count(), **kw)
        started_here = True
    remote = ray.remote(num_cpus=1, max_retries=MAX_RETRIES)(run_task)
    refs = {}
    for k, r in todo:
        log = str(log_dir / "logs" / f"{k}.mcap") if log_dir is not None else None
        refs[remote.remote(r.as_dict(), pid_dir, log)] = (k, r)
    pending = list(refs)
    cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
    try:
        while pending:
            prog.running = min(len(pending), cpus)
            if progress is not None:
                progress(prog)
            ready, pending = ray.wait(pending, num_returns=1, timeout=1.0)
            for ref in ready:
                k, r = refs[ref]
                try:
                    rec = ray.get(ref)
                except Exception as e:  # the worker died MAX_RETRIES + 1 times, or Ray failed
                    rec = {"ok": False, "error": f"{type(e).__name__}: {e}"}
                rec.update(spec=r.as_dict(), code_version=version)
                cache.put(k, rec)
                records[k] = rec
                prog.done += bool(rec.get("ok"))
                prog.failed += not rec.get("ok")
        prog.running = 0
        if progress is not None:
            progress(prog)
    except KeyboardInterrupt:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    finally:
        if started_here:
            ray.shutdown()


def stderr_progress() -> Callable[[Progress], None]:
    """A bar redrawn in place on a terminal, else a line every 10 s (and the last)."""
    last = {"t": 0}
    tty = sys.stderr.isatty()

    def show(p: Progress) -> None:
        now = perf_ns()
        finished = p.done + p.failed == p.total
        if tty:
            sys.stderr.write("\r" + p.line() + ("\n" if finished else ""))
            sys.stderr.flush()
        elif finished or now - last["t"] > 10e9:
            last["t"] = now
            print(p.line(), file=sys.stderr)

    return show
