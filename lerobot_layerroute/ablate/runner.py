"""Running the study: every run's stages in order, ``--jobs`` runs at a time, with progress and ETA.

A run is train -> evaluate each task -> analyse each saved checkpoint (routed runs). Every
command's output goes to ``<run>/logs/<stage>.log``; the study prints one line when a stage
starts or ends (with the elapsed time and the estimated time left) and the training loss as
the trainer logs it (``--verbose=true`` echoes every line). A failed stage is reported with
its log and the study goes on with the other runs (a failed training skips the rest of its
run); the exit status is then 1. Ctrl-C stops every child process.
"""

from __future__ import annotations

import contextlib
import re
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from .config import AblateConfig
from .plan import Run, Stage, analysis_stages, eval_stages, runs, subprocess_env, train_stage

_STEP_RE = re.compile(r"\bstep (\d+) \| loss ([-+0-9.eE]+|nan|inf)")


def fmt_duration(seconds: float | None) -> str:
    if seconds is None:
        return "?"
    seconds = max(0.0, seconds)
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


@dataclass
class Progress:
    """Counts stages and estimates the time left from the seconds per unit measured so far."""

    total: int
    jobs: int
    started: float = field(default_factory=time.monotonic)
    done: int = 0
    #: kind -> [seconds, units] of the finished stages.
    measured: dict[str, list[float]] = field(default_factory=dict)
    #: Stages not finished yet: (kind, units).
    pending: list[tuple[str, float]] = field(default_factory=list)

    def estimate(self, kind: str, units: float) -> float | None:
        seconds_units = self.measured.get(kind)
        if not seconds_units or seconds_units[1] <= 0:
            return None
        return seconds_units[0] / seconds_units[1] * units

    def eta(self) -> str:
        total, unknown = 0.0, set()
        for kind, units in self.pending:
            est = self.estimate(kind, units)
            if est is None:
                unknown.add(kind)
            else:
                total += est
        if not self.pending:
            return "0 s"
        left = fmt_duration(total / max(1, self.jobs))
        if unknown:
            return (
                f">= {left} (no {'/'.join(sorted(unknown))} timed yet)"
                if total
                else "? (timing the first stages)"
            )
        return left

    def finish(self, kind: str, units: float, seconds: float) -> None:
        self.done += 1
        seconds_units = self.measured.setdefault(kind, [0.0, 0.0])
        seconds_units[0] += seconds
        seconds_units[1] += units
        with contextlib.suppress(ValueError):
            self.pending.remove((kind, units))

    def drop(self, kind: str, units: float) -> None:
        try:
            self.pending.remove((kind, units))
            self.total -= 1
        except ValueError:
            pass

    def header(self) -> str:
        elapsed = fmt_duration(time.monotonic() - self.started)
        return f"[ablate {self.done}/{self.total} | {elapsed} elapsed | ETA {self.eta()}]"


@dataclass
class Failure:
    run: str
    stage: str
    returncode: int
    log: Path

    def __str__(self) -> str:
        return f"{self.run} {self.stage}: exit {self.returncode} (log: {self.log})"


class Runner:
    def __init__(self, cfg: AblateConfig, out: Callable[[str], None] | None = None) -> None:
        self.cfg = cfg
        self.env = subprocess_env(cfg)
        self._print = out or (lambda line: print(line, flush=True))
        self._lock = threading.Lock()
        self._procs: set[subprocess.Popen] = set()
        self._stopping = threading.Event()
        self.failures: list[Failure] = []
        self.executed: list[tuple[str, str]] = []
        self.progress = Progress(0, cfg.jobs)

    def log(self, line: str) -> None:
        with self._lock:
            self._print(line)

    # ------------------------------------------------------------------ planning
    def planned_stages(self, run: Run) -> list[Stage]:
        """Every stage of ``run`` still to do, the analyses predicted from the budget."""
        stages: list[Stage] = []
        cfg = self.cfg
        if "train" in cfg.stages:
            stage = train_stage(run)
            if stage is not None:
                stages.append(stage)
        if "eval" in cfg.stages:
            stages.extend(eval_stages(run))
        if "analysis" in cfg.stages and cfg.analysis:
            stages.extend(analysis_stages(run, predicted=True))
        return stages

    def dry_run(self) -> list[list[str]]:
        """Print (and return) every command the study would run now."""
        commands = []
        all_runs = runs(self.cfg)
        for run in all_runs:
            stages = self.planned_stages(run)
            self.log(f"# {run.name} ({run.variant.name}): {len(stages)} stage(s) to run")
            for stage in stages:
                note = f"  # {stage.note}" if stage.note else ""
                self.log(f"$ {_shell_join(stage.cmd)}{note}")
                commands.append(list(stage.cmd))
        self.log(f"# {len(commands)} command(s) for {len(all_runs)} run(s).")
        return commands

    # ------------------------------------------------------------------ running
    def run(self) -> list[Failure]:
        all_runs = runs(self.cfg)
        plans = {run.name: self.planned_stages(run) for run in all_runs}
        todo = [run for run in all_runs if plans[run.name]]
        self.progress = Progress(sum(len(p) for p in plans.values()), self.cfg.jobs)
        self.progress.pending = [(s.kind, s.units) for p in plans.values() for s in p]
        skipped = len(all_runs) - len(todo)
        self.log(
            f"[ablate] {len(all_runs)} run(s) ({len(self.cfg.table_spec.rows)} variant(s) x "
            f"{len(self.cfg.seeds)} seed(s)), {self.progress.total} stage(s) to run"
            + (f"; {skipped} run(s) already complete" if skipped else "")
        )
        if not todo:
            return []
        pool = ThreadPoolExecutor(max_workers=self.cfg.jobs) if self.cfg.jobs > 1 else None
        try:
            if pool is None:
                for run in todo:
                    for stage in self.run_one(run, plans[run.name]):
                        if not self._stopping.is_set():
                            self.execute(run, stage)
            else:
                # Trainings first; a run's evaluations and analyses then go to any free worker.
                owner = {pool.submit(self.run_one, run, plans[run.name]): run for run in todo}
                pending = set(owner)
                while pending:
                    finished = {f for f in pending if f.done()}
                    for future in finished:
                        pending.discard(future)
                        later = future.result()  # run_one: the stages left; execute: a bool
                        for stage in later if isinstance(later, list) else ():
                            follow = pool.submit(self.execute, owner[future], stage)
                            owner[follow] = owner[future]
                            pending.add(follow)
                    if not finished:
                        time.sleep(0.2)  # a polling wait: Ctrl-C reaches this thread
        except KeyboardInterrupt:
            self._stopping.set()
            self.kill_all()
            raise
        finally:
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)
        return self.failures

    def run_one(self, run: Run, planned: Sequence[Stage]) -> list[Stage]:
        """Train ``run`` if needed; return its evaluations and analyses still to do."""
        cfg = self.cfg
        stages = list(planned)
        if stages and stages[0].kind == "train":
            train, stages = stages[0], stages[1:]
            ok = self.execute(run, train)
            last = run.last_step()
            if not ok or last is None or last < cfg.steps:
                if ok:
                    self.log(
                        f"[ablate] {run.name}: training stopped at step {last} of {cfg.steps} "
                        "(--train.trainer.steps_per_run?); start the study again to continue it."
                    )
                self._replace(stages, [])
                return []
        # After a training launch the evaluations are stale and new checkpoints exist: re-derive.
        later = [*(eval_stages(run) if "eval" in cfg.stages else [])]
        if "analysis" in cfg.stages and cfg.analysis:
            later += list(analysis_stages(run))
        self._replace(stages, later)
        if later and (run.last_step() or 0) < cfg.steps:
            where = f"step {run.last_step()}" if run.last_step() else "no checkpoint"
            self.log(f"[ablate] {run.name}: not trained to --steps={cfg.steps} yet ({where}): not evaluated.")
            self._replace(later, [])
            return []
        return later

    def _replace(self, old: Sequence[Stage], new: Sequence[Stage]) -> None:
        """Swap planned stages for the ones actually run (keeps the count and the ETA right)."""
        with self._lock:
            for s in old:
                self.progress.drop(s.kind, s.units)
            for s in new:
                self.progress.total += 1
                self.progress.pending.append((s.kind, s.units))

    def execute(self, run: Run, stage: Stage) -> bool:
        cfg = self.cfg
        if self._stopping.is_set():
            return False
        log_path = run.log_path(stage.key)
        log_path.parent.mkdir(parents=True, exist_ok=True)
        fingerprint = cfg.fingerprint(stage.kind)
        if stage.kind == "train":
            fresh = not stage.note.startswith("resume")
            if fresh and run.train_dir.exists():
                shutil.rmtree(run.train_dir)
            # The final checkpoint changes: its evaluations (and, from scratch, analyses) are stale.
            for marker in (run.root / "stages").glob("eval_*.json"):
                marker.unlink()
            resumed_at = -1 if fresh else (run.last_step() or 0)
            for marker in (run.root / "stages").glob("analysis_*.json"):
                if int(marker.stem.split("_")[1]) > resumed_at:  # a checkpoint trained again
                    marker.unlink()
            run.mark("train.started", fingerprint)
        elif stage.kind == "eval":
            out = Path(_flag(stage.cmd, "--output_dir"))
            if out.exists():
                shutil.rmtree(out)
        elif stage.kind == "analysis":
            out = Path(_flag(stage.cmd, "--output-dir"))
            if out.exists():
                shutil.rmtree(out)
        what = f"{stage.kind} {run.name}" + (f" {stage.key.split('_', 1)[1]}" if stage.kind == "eval" else "")
        note = f" ({stage.note})" if stage.note else ""
        self.log(f"{self.progress.header()} start {what}{note}")
        if cfg.verbose:
            self.log(f"  $ {_shell_join(stage.cmd)}")
        started = time.monotonic()
        rc = self.stream(stage.cmd, log_path, run, stage)
        seconds = time.monotonic() - started
        self.executed.append((run.name, stage.key))
        ok = rc == 0 and self._produced(run, stage)
        if ok:
            with self._lock:
                self.progress.finish(stage.kind, stage.units, seconds)
            if stage.kind == "train":
                last = run.last_step()
                if last is not None and last >= cfg.steps:
                    run.mark("train", fingerprint, seconds=seconds, steps=cfg.steps)
            else:
                run.mark(stage.key, fingerprint, seconds=seconds)
            self.log(f"{self.progress.header()} done  {what} in {fmt_duration(seconds)}")
            return True
        with self._lock:
            self.progress.drop(stage.kind, stage.units)
        failure = Failure(run.name, stage.key, rc if rc != 0 else -1, log_path)
        self.failures.append(failure)
        tail = "".join(_tail(log_path, 12))
        self.log(f"[ablate] FAILED {what}: exit {rc}" + ("" if rc else " (its output is missing)"))
        self.log(f"[ablate] last lines of {log_path}:\n{tail}")
        return False

    def _produced(self, run: Run, stage: Stage) -> bool:
        if stage.kind == "train":
            return run.last_step() is not None
        if stage.kind == "eval":
            return (Path(_flag(stage.cmd, "--output_dir")) / "eval_info.json").is_file()
        return (Path(_flag(stage.cmd, "--output-dir")) / "routing_report.json").is_file()

    def stream(self, cmd: Sequence[str], log_path: Path, run: Run, stage: Stage) -> int:
        with open(log_path, "a") as log:
            log.write(f"$ {_shell_join(cmd)}\n")
            log.flush()
            try:
                proc = subprocess.Popen(
                    list(cmd),
                    stdout=subprocess.PIPE,
                    stderr=subprocess.STDOUT,
                    text=True,
                    errors="replace",
                    bufsize=1,
                    env=self.env,
                )
            except OSError as e:
                log.write(f"cannot start: {e}\n")
                return 127
            with self._lock:
                self._procs.add(proc)
            try:
                assert proc.stdout is not None
                for line in proc.stdout:
                    log.write(line)
                    if self.cfg.verbose:
                        self.log(f"  [{run.name}] {line.rstrip()}")
                    elif stage.kind == "train":
                        m = _STEP_RE.search(line)
                        if m:
                            self.log(
                                f"  [{run.name}] step {m.group(1)}/{self.cfg.steps} loss {float(m.group(2)):.4f}"
                            )
                return proc.wait()
            finally:
                with self._lock:
                    self._procs.discard(proc)

    def kill_all(self) -> None:
        with self._lock:
            procs = list(self._procs)
        for proc in procs:
            if proc.poll() is None:
                proc.terminate()
        for proc in procs:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()


def _flag(cmd: Sequence[str], name: str) -> str:
    for arg in reversed(cmd):
        if arg.startswith(name + "="):
            return arg.split("=", 1)[1]
    raise KeyError(name)


def _tail(path: Path, n: int) -> list[str]:
    try:
        return path.read_text(errors="replace").splitlines(True)[-n:]
    except OSError:
        return []


def _shell_join(cmd: Sequence[str]) -> str:
    import shlex

    return " ".join(shlex.quote(str(c)) for c in cmd)


def echo(line: str) -> None:
    print(line, flush=True, file=sys.stdout)
