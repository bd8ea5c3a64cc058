"""`geonav study`: a study's runs executed as Ray tasks (or one after another), resumable.

The study folder DIR::

    DIR/study.toml              the study file as it was given (the first time)
    DIR/maps/<key>/             each distinct world's map (done.json once built)
    DIR/runs/<run>/             each run: online/ and offline/ run folders, log.txt,
                                result.json (written last: a run with one is finished)
    DIR/results.csv             one row per finished run, in the grid's order
    DIR/summary.json            the pooled figures (`replay.study.report`)
    DIR/report.md, plots.png

Execution: an embedded local Ray by default (started here, one worker per core, stopped
at the end; nothing to set up), or the cluster at ``address`` (``ray://HOST:PORT`` through
Ray Client, or a cluster's ``HOST:PORT``), whose nodes need geonav installed, DIR on a
file system they all see, and their own environment (``OMP_NUM_THREADS=1`` keeps a task
to its core; the embedded Ray sets it). A cluster with Ray's token authentication needs
``RAY_AUTH_MODE=token`` and its token here too. Every map is a task and every run a task
that waits for its map. A run that fails is recorded with its error and the others go
on. Interrupted (Ctrl-C, SIGTERM, or a killed process), the study keeps every finished
run; ``resume`` runs only the others (and, with ``retry_failed``, the failed ones again).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from geonav.errors import InputError
from geonav.files import atomic_file
from replay.cluster import start_ray
from replay.study.report import write_results
from replay.study.spec import RunSpec, Study, describe, read_study
from replay.study.tasks import prepare_map, run_flight, run_pairs

logger = logging.getLogger(__name__)

RESULT = "result.json"
"""A run's result, written last: a run folder with one is finished."""


def run_dir(out: Path, run: RunSpec) -> Path:
    """The folder of `run` in the study folder `out`."""
    return out / "runs" / run.run_id


def _finished(out: Path, study: Study, retry_failed: bool) -> dict[str, dict[str, Any]]:
    done: dict[str, dict[str, Any]] = {}
    for run in study.runs:
        p = run_dir(out, run) / RESULT
        if not p.is_file():
            continue
        try:
            result: dict[str, Any] = json.loads(p.read_text())
        except (OSError, ValueError):
            continue  # a result cut short: the run is redone
        if result.get("status") == "failed" and retry_failed:
            continue
        result["index"], result["values"] = run.index, run.values  # the grid as it is now
        done[run.run_id] = result
    return done


def _save(out: Path, run: RunSpec, result: dict[str, Any]) -> dict[str, Any]:
    folder = run_dir(out, run)
    folder.mkdir(parents=True, exist_ok=True)
    with atomic_file(folder / RESULT) as tmp:
        tmp.write_text(json.dumps(result, default=str))
    return result


def execute_run(run: RunSpec, made: dict[str, Any], out: str) -> dict[str, Any]:
    """One run of the study in `out`, its result saved in its folder (a task's body)."""
    folder = run_dir(Path(out), run)
    if run.pairs is not None:
        return _save(Path(out), run, run_pairs(run, folder))
    return _save(Path(out), run, run_flight(run, made, folder))


def _prepare_out(study: Study, out: Path, resume: bool) -> None:
    marker = out / "study.toml"
    if out.exists() and any(out.iterdir()):
        if not marker.is_file():
            raise InputError(f"{out}: exists and is not a study folder (give another --out)")
        if not resume:
            raise InputError(f"{out}: holds a study already (--resume finishes it)")
        return
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(study.path, marker)


@contextmanager
def _sigterm_interrupts() -> Iterator[None]:
    """SIGTERM ends the study as Ctrl-C does (in the main thread only)."""

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    try:
        old = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def run_study(
    study: Study | Path | str,
    out: Path | str,
    resume: bool = False,
    retry_failed: bool = False,
    address: str | None = None,
    workers: int | None = None,
    sequential: bool = False,
    progress: bool = False,
) -> dict[str, Any]:
    """Run a study into `out` and write its results; returns the summary.

    Args:
        study: The study (`read_study`) or its file.
        out: The study folder (see the module docstring).
        resume: Finish the study in `out` (its finished runs are kept).
        retry_failed: With `resume`, run the failed runs again too.
        address: A Ray cluster to run on; None: an embedded local one.
        workers: Tasks at once on the embedded Ray (default: one per core).
        sequential: No Ray: every run one after the other in this process.
        progress: Show a progress bar.

    Raises:
        InputError: A bad study file, `out` in the way, no Ray cluster at `address`.
        KeyboardInterrupt: Interrupted; what finished is kept and written.
    """
    if not isinstance(study, Study):
        study = read_study(study)
    out = Path(out)
    if workers is not None and workers < 1:
        raise InputError(f"--workers: expected at least 1, got {workers}")
    if sequential and address is not None:
        raise InputError("--sequential runs in this process, without --address")
    _prepare_out(study, out, resume)
    done = _finished(out, study, retry_failed)
    todo = [r for r in study.runs if r.run_id not in done]
    if done:
        logger.info("%s: %d of %d runs finished already", out, len(done), len(study.runs))
    results = list(done.values())
    n_workers = 1 if sequential else (workers or os.cpu_count() or 1)
    extra = {"executor": "sequential" if sequential else ("ray" if address is None else address),
             "workers": n_workers}  # fmt: skip
    t0 = time.perf_counter()
    run = _sequential if sequential else _on_ray
    try:
        with _sigterm_interrupts():
            run(study, out, todo, results.append, address, n_workers, progress)
    except KeyboardInterrupt:
        # what is on disk: a task may have finished after the last one collected here
        results = list(_finished(out, study, retry_failed=False).values())
        logger.warning(
            "%s: interrupted with %d of %d runs finished; --resume finishes it",
            out, len(results), len(study.runs),
        )  # fmt: skip
        write_results(study, out, results, {**extra, "wall_s": time.perf_counter() - t0})
        raise
    summary = write_results(study, out, results, {**extra, "wall_s": time.perf_counter() - t0})
    failed = [r for r in results if r["status"] != "ok"]
    if failed:
        logger.warning("%d of %d runs failed (their errors: %s)", len(failed), len(results),
                       out / "results.csv")  # fmt: skip
    return summary


def _bar(total: int, progress: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc="runs", unit="run", disable=not progress or total == 0)


def _sequential(
    study: Study,
    out: Path,
    todo: list[RunSpec],
    keep: Callable[[dict[str, Any]], None],
    address: str | None,
    workers: int,
    progress: bool,
) -> None:
    made: dict[str, dict[str, Any]] = {}
    with _bar(len(todo), progress) as bar:
        for run in todo:
            key = run.world.key()
            if key not in made:  # a pairs study's runs make their own maps
                made[key] = (
                    {} if run.pairs is not None else prepare_map(run.world, out / "maps" / key)
                )
            bar.set_postfix_str(describe(run), refresh=False)
            keep(execute_run(run, made[key], str(out)))
            bar.update(1)


def _on_ray(
    study: Study,
    out: Path,
    todo: list[RunSpec],
    keep: Callable[[dict[str, Any]], None],
    address: str | None,
    workers: int,
    progress: bool,
) -> None:
    if not todo:
        return
    ray = start_ray(address, workers, "geonav study")
    try:
        prepare = ray.remote(num_cpus=1, max_retries=0)(prepare_map)
        execute = ray.remote(num_cpus=1, max_retries=0)(execute_run)
        maps = {}
        for run in todo:
            key = run.world.key()
            if key not in maps:  # a pairs study's runs make their own maps
                maps[key] = (
                    {}
                    if run.pairs is not None
                    else prepare.remote(run.world, str(out / "maps" / key))
                )
        pending = {execute.remote(run, maps[run.world.key()], str(out)): run for run in todo}
        failed = 0
        with _bar(len(todo), progress) as bar:
            try:
                while pending:
                    ready, _ = ray.wait(list(pending), num_returns=1)
                    for ref in ready:
                        run = pending.pop(ref)
                        try:
                            result = ray.get(ref)
                        except Exception as exc:  # the worker itself died
                            result = _save(out, run, _task_failed(run, exc))
                        failed += result["status"] != "ok"
                        keep(result)
                        bar.set_postfix_str(f"{failed} failed", refresh=False)
                        bar.update(1)
            except KeyboardInterrupt:
                for ref in pending:
                    ray.cancel(ref, force=True)
                raise
    finally:
        ray.shutdown()


def _task_failed(run: RunSpec, exc: BaseException) -> dict[str, Any]:
    error = "task: " + " ".join(str(exc).split())
    return {"run": run.run_id, "index": run.index, "values": run.values, "status": "failed",
            "error": error[:500]}  # fmt: skip
