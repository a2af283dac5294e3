"""Resumable phases, and the commands they run: what ``limt demo`` and ``limt experiment`` share.

A :class:`Phase` has a fingerprint (its settings and its inputs' fingerprints), a ``done`` test on its outputs
and a ``run`` that continues from whatever its outputs already hold. :class:`PhaseRunner` keeps a state file
and, for each phase in order: skips it when it is done with the same fingerprint, deletes its outputs and
redoes it when the fingerprint changed, and otherwise runs it (a phase cut short resumes, its time adds up).

:func:`run_logged` runs a console script with its output appended to a log (and echoed when asked);
:func:`lerobot_train` runs LeRobot's trainer into a folder, resuming from its last checkpoint.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from limt_lerobot.io import atomic_write_json


class PhaseError(RuntimeError):
    """A phase or a command it ran failed; the message says what, where the log is, and how to resume."""


def fingerprint(*parts) -> str:
    """A short stable hash of JSON-able parts (settings, other fingerprints)."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


REPO_ROOT = Path(__file__).resolve().parents[2]  # the project checkout (configs/, results/ live here)
CODE_PATHS = ("limt_lerobot", "policies", "dataset_tools", "configs")  # what a run's numbers depend on


def code_version(root: str | Path | None = None) -> str | None:
    """The git commit of the project checkout at ``root`` (this package's own by default), with ``+dirty`` when
    tracked files under :data:`CODE_PATHS` differ from it; None outside a git checkout or without git. A result
    file records it, so that a figure can be traced to the code that made it."""
    root = Path(root) if root is not None else REPO_ROOT
    if not (root / ".git").exists():
        return None
    try:
        git = ["git", "-C", str(root)]
        head = subprocess.run(
            [*git, "rev-parse", "HEAD"], capture_output=True, text=True, check=True, timeout=30
        )
        changed = subprocess.run(
            [*git, "status", "--porcelain", "--untracked-files=no", "--", *CODE_PATHS],
            capture_output=True,
            text=True,
            check=True,
            timeout=30,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return head.stdout.strip() + ("+dirty" if changed.stdout.strip() else "")


def check_one_checkout(root: str | Path | None = None, plugin_origin: str | Path | None = None) -> None:
    """Refuse a run whose policy plugin (``lerobot_policy_limt``) comes from another checkout than this package:
    the commit a result file records would not describe the code that trained it. That happens with a second
    checkout on ``PYTHONPATH`` while the editable install maps the plugin to the first one."""
    root = Path(root) if root is not None else REPO_ROOT
    if not (root / ".git").exists():
        return  # an installed package, not a checkout: no commit is recorded, nothing to mix
    if plugin_origin is None:
        import importlib.util

        spec = importlib.util.find_spec("lerobot_policy_limt")  # located, not imported
        if spec is None or spec.origin is None:
            return
        plugin_origin = spec.origin
    origin = Path(plugin_origin).resolve()
    if not origin.is_relative_to(root.resolve()):
        raise RuntimeError(
            f"lerobot_policy_limt is imported from {origin.parent}, but limt_lerobot from the checkout {root}: "
            f"a run would mix two checkouts and record {root}'s commit for both. Put {root / 'policies'} on "
            "PYTHONPATH beside the checkout (PYTHONPATH=CHECKOUT:CHECKOUT/policies) or reinstall it editable."
        )


# the installed packages a run's numbers depend on: the same code and seed can train another model under others
ENVIRONMENT_PACKAGES = (
    "torch",
    "numpy",
    "lerobot",
    "transformers",
    "sentence-transformers",
    "pybullet",
    "gymnasium",
    "datasets",
)


def environment() -> dict:
    """What a run ran on besides the code: Python, the versions of :data:`ENVIRONMENT_PACKAGES` (None where one is
    not installed), the machine (architecture, OS, host name), the CPU model and the instruction set torch's
    kernels use. A result file records it beside
    :func:`code_version`."""
    import importlib.metadata as md
    import platform

    versions = {}
    for name in ENVIRONMENT_PACKAGES:
        try:
            versions[name] = md.version(name)
        except md.PackageNotFoundError:
            versions[name] = None
    cpu = platform.processor() or None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        import torch

        capability = torch.backends.cpu.get_cpu_capability()
    except Exception:  # torch absent or too old to say
        capability = None
    return {
        "python": platform.python_version(),
        "packages": versions,
        "machine": {"arch": platform.machine(), "os": platform.platform(), "host": platform.node() or None},
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "torch_cpu_capability": capability,
    }


def format_seconds(s: float | None) -> str:
    if s is None:
        return "-"
    m, sec = divmod(int(round(s)), 60)
    return f"{m}m{sec:02d}s" if m else f"{sec}s"


@dataclass
class Phase:
    """One resumable step: ``run`` continues from its outputs, ``done`` says whether they are complete."""

    name: str
    run: Callable[[], None]
    done: Callable[[], bool]
    fingerprint: str
    outputs: Sequence[Path] = ()
    describe: str = ""


@dataclass
class PhaseRunner:
    """Runs phases in order against the state file ``state_path`` (``{"phases": {name: {...}}}`` plus what
    ``extra_state`` returns), so a rerun skips, redoes or resumes each one."""

    state_path: Path
    say: Callable[[str], None] = print
    extra_state: Callable[[], dict] = dict
    adopt_unrecorded: bool = False  # a phase the state never saw keeps its outputs (a folder from older code)
    state: dict = field(init=False)

    def __post_init__(self):
        self.state_path = Path(self.state_path)
        self.state = json.loads(self.state_path.read_text()) if self.state_path.is_file() else {}
        self.state.setdefault("phases", {})

    def save(self) -> None:
        self.state.update(self.extra_state())
        atomic_write_json(self.state_path, self.state)

    def entry(self, name: str) -> dict:
        return self.state["phases"].setdefault(name, {})

    def record_command(self, name: str, command: str) -> None:
        """Keep the first command of a phase (a resume keeps the original one)."""
        commands = self.entry(name).setdefault("commands", [])
        if not commands:
            commands.append(command)

    def run(self, phases: Sequence[Phase]) -> None:
        n = len(phases)
        for i, ph in enumerate(phases, 1):
            entry = self.state["phases"].get(ph.name, {})
            fresh = entry.get("fingerprint") == ph.fingerprint or (
                self.adopt_unrecorded and "fingerprint" not in entry
            )
            if (
                fresh and ph.done()
            ):  # complete with these settings (maybe killed just before it was marked so)
                if not entry.get("done"):
                    entry.update(done=True, seconds=entry.get("seconds_so_far"))
                    self.save()
                self.say(
                    f"[{i}/{n}] {ph.name}: complete, skipped (ran in {format_seconds(entry.get('seconds'))})"
                )
                continue
            if not fresh:
                for path in ph.outputs:
                    if Path(path).exists():
                        self.say(
                            f"[{i}/{n}] {ph.name}: settings changed since {path} was written; redoing it"
                        )
                        shutil.rmtree(path)
            self.state["phases"][ph.name] = {
                "fingerprint": ph.fingerprint,
                "done": False,
                "seconds_before": entry.get("seconds_so_far", 0.0) if fresh else 0.0,
                "commands": entry.get("commands", []) if fresh else [],
            }
            self.save()
            self.say(f"[{i}/{n}] {ph.name}: {ph.describe}" if ph.describe else f"[{i}/{n}] {ph.name}")
            t0 = time.perf_counter()
            try:
                ph.run()
            finally:
                st = self.state["phases"][ph.name]
                st["seconds_so_far"] = st.get("seconds_before", 0.0) + time.perf_counter() - t0
                self.save()
            if not ph.done():
                raise PhaseError(f"phase {ph.name} finished but its output is incomplete")
            st = self.state["phases"][ph.name]
            st.update(done=True, seconds=st["seconds_so_far"], finished=time.strftime("%Y-%m-%d %H:%M:%S"))
            self.save()
            self.say(f"[{i}/{n}] {ph.name}: done in {format_seconds(st['seconds'])}")


# ------------------------------------------------------------------------------------------------ commands
def console_command(script: str, module: str) -> list[str]:
    """The venv's console script ``script``, else ``python -m module``."""
    exe = Path(sys.executable).parent / script
    return [str(exe)] if exe.is_file() else [sys.executable, "-m", module]


# glibc malloc settings for training processes. PyTorch's CPU tensors come from malloc, and glibc maps blocks
# over its mmap threshold (at most 32 MiB, under a LIMT update's largest activations) fresh for each one, so
# every update faults them in again page by page; backed by transparent huge pages they fault in 2 MiB at a
# time (bench/malloc_speed.py measures it). glibc reads GLIBC_TUNABLES only when a process starts.
MALLOC_SETTINGS = "glibc.malloc.hugetlb=1"


def _glibc() -> bool:
    try:
        return os.confstr("CS_GNU_LIBC_VERSION").startswith("glibc")
    except (AttributeError, ValueError, OSError):  # not a glibc system
        return False


def with_malloc_settings(env: Mapping[str, str]) -> dict:
    """``env`` with ``GLIBC_TUNABLES=MALLOC_SETTINGS`` on glibc Linux, unless ``env`` already names
    ``GLIBC_TUNABLES`` (set it, even empty, to keep glibc's defaults)."""
    env = dict(env)
    if _glibc():
        env.setdefault("GLIBC_TUNABLES", MALLOC_SETTINGS)
    return env


def offline_env(torch_threads: int = 0, **extra: str) -> dict:
    """The environment of a child command: nothing from a hub at run time, unbuffered output, and
    ``torch_threads`` intra-op threads when > 0, and :data:`MALLOC_SETTINGS`."""
    env = with_malloc_settings(os.environ)
    env.setdefault("HF_HUB_OFFLINE", "1")
    env.setdefault("TRANSFORMERS_OFFLINE", "1")
    env.setdefault("PYTHONUNBUFFERED", "1")
    if torch_threads > 0:
        env.update(OMP_NUM_THREADS=str(torch_threads), MKL_NUM_THREADS=str(torch_threads))
    env.update(extra)
    return env


def run_logged(
    argv: Sequence[str],
    log: Path,
    env: dict | None = None,
    cwd: str | Path | None = None,
    echo: bool = False,
    what: str = "",
) -> None:
    """Run ``argv`` with its output appended to ``log`` (and to the terminal with ``echo``); a non-zero exit
    raises :class:`PhaseError` with the log's last lines."""
    log = Path(log)
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "ab") as f:
        f.write(f"\n# {time.strftime('%Y-%m-%d %H:%M:%S')} $ {' '.join(map(str, argv))}\n".encode())
        f.flush()
        proc = subprocess.Popen(
            list(map(str, argv)),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env=env,
            cwd=None if cwd is None else str(cwd),
        )
        try:
            for chunk in iter(lambda: proc.stdout.read1(65536), b""):
                f.write(chunk)
                if echo:
                    sys.stdout.write(chunk.decode(errors="replace"))
                    sys.stdout.flush()
            rc = proc.wait()
        except BaseException:
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
            raise
    if rc != 0:
        tail = log.read_text(errors="replace").splitlines()[-25:]
        raise PhaseError(
            f"{what or Path(argv[0]).name} failed (exit {rc}):\n" + "\n".join(tail) + f"\nFull log: {log}."
        )


def lerobot_train_step(out_dir: Path) -> int | None:
    """The step of ``out_dir``'s last lerobot-train checkpoint (None: no checkpoint yet)."""
    f = Path(out_dir) / "checkpoints" / "last" / "training_state" / "training_step.json"
    try:
        return int(json.loads(f.read_text())["step"])
    except (OSError, ValueError, KeyError):
        return None


def lerobot_train(
    out_dir: Path,
    args: Sequence[str],
    log: Path,
    env: dict | None = None,
    cwd: str | Path | None = None,
    echo: bool = False,
    say: Callable[[str], None] | None = None,
    what: str = "lerobot-train",
) -> Path:
    """``lerobot-train args --output_dir=out_dir``, or, when ``out_dir`` holds a checkpoint, the resume of that run
    (its own ``train_config.json``). Returns the last checkpoint's ``pretrained_model``."""
    out_dir = Path(out_dir)
    last = out_dir / "checkpoints" / "last" / "pretrained_model"
    if (last / "train_config.json").is_file():
        if say is not None:
            say(f"lerobot-train: resuming {out_dir} from step {lerobot_train_step(out_dir)}")
        argv = [f"--config_path={last / 'train_config.json'}", "--resume=true"]
    else:
        shutil.rmtree(
            out_dir, ignore_errors=True
        )  # lerobot-train refuses an existing folder without a checkpoint
        argv = [*args, f"--output_dir={out_dir}"]
    run_logged(
        console_command("lerobot-train", "lerobot.scripts.lerobot_train") + argv,
        log,
        env=env,
        cwd=cwd,
        echo=echo,
        what=what,
    )
    if not (last / "model.safetensors").is_file():
        raise PhaseError(f"{what} finished without {last}; log: {log}")
    return last
