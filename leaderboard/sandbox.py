"""Run a submission's policy in a sandboxed subprocess and talk to it over a pipe.

The sandbox (Linux, util-linux's ``unshare`` and ``setpriv``, coreutils' ``chroot``):

- **no network**: the process gets a network namespace of its own
  (``unshare --net``), whose only interface, loopback, is down: every
  connection fails with ``Network is unreachable``, to 127.0.0.1 as to
  anywhere else;
- **a root of its own**: in a mount namespace of its own, a read-only tmpfs
  holding read-only binds of only what the policy needs (:func:`sandbox_binds`:
  the system's programs and libraries, the Python runtime and virtual
  environment, ltbench's own packages, the staged submission), ``/dev``'s
  five harmless devices, its own ``/proc`` and a scratch ``tmpfs`` at ``/tmp``
  (``HOME`` and ``TMPDIR``; :attr:`SandboxLimits.scratch_mib`), entered with
  ``chroot``: no host home folder, host ``/tmp``, Unix socket, board or
  secret is there to read, write or connect to. Any step of building it that
  fails refuses the sandbox (it never starts less isolated than this says);
- **an unprivileged uid of its own** (from :data:`SANDBOX_UID_BASE`, no host
  user's) with no supplementary groups, all capabilities dropped (bounding
  set emptied, ``no_new_privs``) before Python starts, so nothing of the
  above can be undone;
- **no secrets**: the files named in :attr:`SandboxLimits.hidden` (the
  board's seed secret) are not in its root, and read as empty should one
  lie inside a bound folder;
- **its own processes only**: a PID namespace of its own (``unshare --pid
  --fork --mount-proc``), so ``/proc`` lists only the policy's processes,
  no evaluator or host process can be signalled (or its environment read),
  and the namespace dies with the sandbox (``--kill-child``);
- **its own code only**: ``python -I`` (no ``PYTHON*`` variables, no user
  site, no current folder on ``sys.path``) with the staged copy of the
  submission folder first on ``sys.path``; the installed packages (numpy,
  torch, ltbench) are importable as libraries;
- **resource limits** (``setrlimit`` before the sandbox starts, inherited and
  not raisable without privileges): address space (``RLIMIT_AS``, the memory
  limit), CPU seconds (``RLIMIT_CPU``, a backstop), file size and processes
  (``RLIMIT_NPROC`` of its own uid: a fork bomb stops there);
- **time limits**, kept by the evaluator: every answer must arrive within
  the per-step limit (the load limit for building the policy), and an
  episode's answers together within the per-episode limit.

The evaluator keeps the environment; the policy sees only observations, and
the seeds it is given are derived from (not equal to) the evaluation seeds,
so it cannot replay an episode in a simulator of its own. Any failure (an
exception, a crash, a hang, a bad action, a limit) raises
:class:`PolicyFailure` naming it, and the process is killed; the caller
records the failure and starts a fresh process for the next episode.
"""

from __future__ import annotations

import collections
import hashlib
import importlib.util
import itertools
import os
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ltbench.core.errors import ConfigError, LtbenchError
from ltbench.core.policy import Policy
from ltbench.core.types import ACTION_DIM, ActionBatch, BoolMask, ObsBatch, PolicyMetadata
from ltbench.leaderboard.protocol import (
    ProtocolError,
    encode,
    read_message,
    space_to_json,
    write_all,
)

STDERR_TAIL_BYTES = 16 * 1024
"""How much of a policy's standard error is kept for failure messages."""

# In the new mount and PID namespaces (this shell is PID 1's parent-to-be):
# build a root of its own on a tmpfs holding only the read-only binds it is
# given, a /dev of five devices, a /proc of the namespace and the scratch
# tmpfs at /tmp; mask the hidden files that fall inside a bind; make the root
# read-only; then chroot into it and drop to the sandbox's uid with no
# capabilities before the command runs. Arguments: the root (an empty host
# folder), the uid, the scratch size in MiB, the count of binds and the binds,
# the count of hidden files and the files, the working folder, the command.
# Any step that fails refuses the sandbox (set -e, and each mount checked).
_SANDBOX_SCRIPT = r"""
set -eu
fail() { echo "sandbox: $*" >&2; exit 1; }
root="$1"; uid="$2"; scratch_mib="$3"; count="$4"; shift 4
mount -t tmpfs -o size=1m,mode=755 ltbench-root "$root" || fail "no root tmpfs"
mkdir "$root/tmp"  # the scratch first: a bind under /tmp (the staged submission) goes on it
mount -t tmpfs -o "size=${scratch_mib}m,mode=1777,nosuid,nodev" ltbench-scratch "$root/tmp" \
  || fail "no scratch tmpfs"
while [ "$count" -gt 0 ]; do
  src="$1"; shift; count=$((count - 1))
  if [ -L "$src" ]; then  # a top-level link of a merged /usr (/bin -> usr/bin)
    ln -s "$(readlink "$src")" "$root$src" || fail "could not link $src"; continue
  fi
  if [ -d "$src" ]; then mkdir -p "$root$src"
  else mkdir -p "$root$(dirname "$src")"; : > "$root$src"; fi
  mount --bind "$src" "$root$src" || fail "could not bind $src"
  mount -o remount,bind,ro "$root$src" || fail "could not make $src read-only"
done
count="$1"; shift
while [ "$count" -gt 0 ]; do
  if [ -e "$root$1" ]; then
    mount --bind /dev/null "$root$1" || fail "could not hide $1"
  fi
  shift; count=$((count - 1))
done
workdir="$1"; shift
mkdir "$root/dev" "$root/proc"
mount -t tmpfs -o size=64k,mode=755 ltbench-dev "$root/dev" || fail "no /dev"
for dev in null zero full random urandom; do
  : > "$root/dev/$dev"; mount --bind "/dev/$dev" "$root/dev/$dev" || fail "no /dev/$dev"
done
mount -o remount,ro "$root/dev" || fail "could not make /dev read-only"
mount -t proc -o nosuid,nodev,noexec proc "$root/proc" || fail "no /proc"
mount -o remount,ro "$root" || fail "could not make the root read-only"
exec chroot "$root" setpriv --reuid="$uid" --regid="$uid" --clear-groups \
  --bounding-set=-all --inh-caps=-all --no-new-privs -- \
  sh -c 'cd "$0" && exec "$@"' "$workdir" "$@"
"""

SANDBOX_UID_BASE = 1_500_000_000
"""Sandboxed policies run as uids from here up, none of them a host user's:
each sandbox its own (from the evaluator's PID and a counter), so one
sandbox's process limit (``RLIMIT_NPROC`` counts a uid's processes) and
signals never reach another's."""

_SYSTEM_PATHS = ("/usr", "/bin", "/sbin", "/lib", "/lib32", "/lib64", "/libx32",
                 "/etc/ld.so.cache", "/sys/devices/system/cpu")
"""Host paths every sandbox sees, read-only: the system's programs and shared
libraries, the loader's cache, and the CPU list that torch reads."""

_PACKAGES = ("ltbench", "ltbench.envs", "ltbench.baselines", "ltbench.robottt",
             "ltbench.leaderboard")
"""The packages a policy may import from ltbench's own install."""

_uids = itertools.count()


def sandbox_binds(folder: Path) -> list[str]:
    """The host paths a sandbox sees (read-only): the system's, the Python
    runtime (its prefix, the virtual environment's, ``sys.path``), ltbench's
    own packages, and the staged submission ``folder``. Nothing else of the
    host: no home folder (the runtime may live in one: only its folder is
    bound), no host ``/tmp``, no sockets, no secrets."""
    paths = [p for p in _SYSTEM_PATHS if os.path.lexists(p)]
    links = {p for p in paths if os.path.islink(p)}
    python = [sys.base_prefix, sys.prefix]  # what ``python -I`` puts on sys.path
    for name in _PACKAGES:
        spec = importlib.util.find_spec(name)
        python += list(spec.submodule_search_locations or []) if spec else []
    real = sorted({os.path.realpath(p) for p in [*python, str(folder)] if os.path.exists(p)})
    real = [p for p in real if p != "/"]
    kept: list[str] = []
    for path in real:  # a path inside another bound one comes with it
        inside = [*kept, *(p for p in paths if p not in links)]
        if not any(path == k or path.startswith(k.rstrip("/") + "/") for k in inside):
            kept.append(path)
    return [*paths, *kept]


class PolicyFailure(LtbenchError):
    """A sandboxed policy failed; ``kind`` says how, the message what happened."""

    KINDS = ("raised", "crashed", "timeout", "memory", "bad_action", "protocol")

    def __init__(self, kind: str, message: str) -> None:
        assert kind in self.KINDS, kind
        super().__init__(message)
        self.kind = kind


@dataclass(frozen=True)
class SandboxLimits:
    """The limits one sandboxed policy process runs under."""

    step_s: float = 10.0
    """Seconds an answer to one request (``act``, ``reset``) may take."""
    episode_s: float = 900.0
    """Seconds of policy time (all its answers) one episode may take."""
    load_s: float = 180.0
    """Seconds to start the process and build the policy."""
    memory_mib: int = 8192
    """Address-space limit (``RLIMIT_AS``) in MiB."""
    cpu_s: int = 7200
    """CPU seconds of one process (``RLIMIT_CPU``): a backstop behind the time limits."""
    file_mib: int = 64
    """Largest file the process may write (``RLIMIT_FSIZE``), in MiB."""
    processes: int = 64
    """Processes and threads the policy may run at once (``RLIMIT_NPROC`` of
    its own uid): a fork bomb stops there."""
    scratch_mib: int = 64
    """Size of the scratch tmpfs (``/tmp``, also ``HOME``): a policy that fills
    it gets "No space left on device", and the host's disk is never touched."""
    hidden: tuple[str, ...] = ()
    """Host files the policy must not read (the board's seed secret): each
    reads as empty inside the sandbox (``/dev/null`` is bound over it)."""

    def __post_init__(self) -> None:
        for name in ("step_s", "episode_s", "load_s", "memory_mib", "cpu_s", "file_mib",
                     "processes", "scratch_mib"):
            value = getattr(self, name)
            if not value > 0:
                raise ConfigError(f"sandbox limit {name} must be > 0, got {value}")


def derived_seed(seed: int | None) -> int | None:
    """The seed a sandboxed policy is given for evaluation seed ``seed``."""
    if seed is None:
        return None
    digest = hashlib.sha256(f"ltbench-policy-seed:{int(seed)}".encode()).digest()
    return int.from_bytes(digest[:4], "little")


def check_sandbox_tools() -> None:
    """Raise :class:`ConfigError` unless the sandbox can be built here."""
    missing = [t for t in ("unshare", "setpriv", "mount", "chroot") if shutil.which(t) is None]
    if missing:
        raise ConfigError(f"the sandbox needs {', '.join(missing)} (util-linux, coreutils)")
    if os.geteuid() != 0:
        raise ConfigError("the sandbox needs root (network and mount namespaces, "
                          "read-only remounts); run ltbench submit as root or in a container")


def _readable(folder: Path) -> None:
    """Let the sandbox's uid read the staged submission (``tempfile`` makes
    folders only its owner can read); its parents inside the sandbox are the
    root's, which anyone may enter."""
    for path in [folder, *folder.rglob("*")]:
        if path.is_symlink():
            continue
        mode = path.stat().st_mode
        path.chmod(mode | (0o555 if path.is_dir() else 0o444))


class PolicyProcess:
    """One sandboxed ``ltbench.leaderboard.child`` process and its pipes."""

    def __init__(self, folder: Path, entry_point: str, limits: SandboxLimits) -> None:
        check_sandbox_tools()
        self.limits = limits
        self.uid = SANDBOX_UID_BASE + (os.getpid() % 100_000) * 1000 + next(_uids) % 1000
        self._root = Path(tempfile.mkdtemp(prefix="ltbench-sandbox-"))  # where its root is mounted
        _readable(folder)
        binds = sandbox_binds(folder)
        command = [
            "unshare", "--net", "--mount", "--propagation", "private",
            "--pid", "--fork", "--kill-child", "--mount-proc", "--",
            "sh", "-c", _SANDBOX_SCRIPT, "sandbox", str(self._root), str(self.uid),
            str(limits.scratch_mib), str(len(binds)), *binds,
            str(len(limits.hidden)), *limits.hidden, str(folder),
            sys.executable, "-I", "-m", "ltbench.leaderboard.child", str(folder), entry_point,
        ]
        env = {"PATH": "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
               "HOME": "/tmp", "TMPDIR": "/tmp", "LANG": "C.UTF-8", "OMP_NUM_THREADS": "1",
               "PYTHONDONTWRITEBYTECODE": "1"}
        self.proc = subprocess.Popen(
            command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            env=env, cwd=str(folder), start_new_session=True, preexec_fn=self._set_limits,
        )
        self._stderr: collections.deque[bytes] = collections.deque()
        self._stderr_size = 0
        assert self.proc.stdin is not None
        os.set_blocking(self.proc.stdin.fileno(), False)  # writes go through write_all
        self._drain = threading.Thread(target=self._drain_stderr, daemon=True)
        self._drain.start()
        try:
            self._wait_ready()
        except ConfigError:
            self.close()
            raise

    def _wait_ready(self) -> None:
        """Wait for the child's ``ready``: until then nothing of the submission
        has run, so a failure is the sandbox's (raised as :class:`ConfigError`,
        which stops the evaluation: it is not the policy's doing)."""
        assert self.proc.stdout is not None
        try:
            hello, _ = read_message(self.proc.stdout.fileno(),
                                    time.monotonic() + self.limits.load_s)
        except ProtocolError as err:
            self.kill()
            raise ConfigError(f"the sandbox did not start ({err}; exit code "
                              f"{self.proc.returncode}): {self.stderr_tail() or 'no output'}"
                              " (it needs root, unshare, setpriv and mount; is --memory-mib "
                              "too low for Python to start?)") from None
        if hello.get("op") != "ready":
            self.kill()
            raise ConfigError(f"the sandbox sent {hello.get('op')!r} before 'ready'")

    def _set_limits(self) -> None:
        """Runs in the child between fork and exec (``preexec_fn``)."""
        mib = 1024 * 1024
        resource.setrlimit(resource.RLIMIT_AS, (self.limits.memory_mib * mib,) * 2)
        resource.setrlimit(resource.RLIMIT_CPU, (self.limits.cpu_s, self.limits.cpu_s + 5))
        resource.setrlimit(resource.RLIMIT_FSIZE, (self.limits.file_mib * mib,) * 2)
        resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
        # counts the processes (and threads) of the sandbox's own uid; root,
        # which builds the sandbox, is exempt until setpriv drops to that uid
        resource.setrlimit(resource.RLIMIT_NPROC, (self.limits.processes,) * 2)

    def _drain_stderr(self) -> None:
        """Keep the last :data:`STDERR_TAIL_BYTES` of the process's stderr."""
        assert self.proc.stderr is not None
        fd = self.proc.stderr.fileno()
        for line in iter(lambda: os.read(fd, 4096), b""):
            self._stderr.append(line)
            self._stderr_size += len(line)
            while self._stderr_size > STDERR_TAIL_BYTES and len(self._stderr) > 1:
                self._stderr_size -= len(self._stderr.popleft())

    def stderr_tail(self, lines: int = 5) -> str:
        text = b"".join(self._stderr).decode(errors="replace").strip().splitlines()
        return " | ".join(text[-lines:])

    def request(self, header: dict[str, Any], arrays: dict[str, np.ndarray] | None,
                timeout_s: float) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """Send one request and wait at most ``timeout_s`` for its answer."""
        assert self.proc.stdin is not None and self.proc.stdout is not None
        deadline = time.monotonic() + timeout_s
        try:
            write_all(self.proc.stdin.fileno(), encode(header, arrays), deadline)
            answer, out = read_message(self.proc.stdout.fileno(), deadline)
        except ProtocolError as err:
            raise self._failure(err, timeout_s) from None
        if answer["op"] == "error":
            self.kill()
            kind = "memory" if answer.get("kind") == "memory" else "raised"
            text = str(answer.get("message", "unknown error"))
            if kind == "memory":
                text = (f"exceeded the memory limit ({self.limits.memory_mib} MiB): {text}")
            else:
                text = f"the policy raised {text}"
            raise PolicyFailure(kind, text)
        return answer, out

    def _failure(self, err: ProtocolError, timeout_s: float) -> PolicyFailure:
        kind = err.kind
        if kind == "timeout":
            self.kill()
            return PolicyFailure("timeout", f"no answer within {timeout_s:g} s (timed out)")
        if kind == "malformed":
            self.kill()
            return PolicyFailure("protocol", f"the policy process sent a bad message: {err}")
        code = self._wait_exit()
        tail = self.stderr_tail()
        if code is not None and code < 0:
            sig = signal.Signals(-code).name
            what = {"SIGXCPU": f"exceeded the CPU limit ({self.limits.cpu_s} s)",
                    "SIGKILL": "was killed (SIGKILL; out of memory?)",
                    "SIGSEGV": "crashed with a segmentation fault"}.get(sig, f"died of {sig}")
            return PolicyFailure("crashed", f"the policy process {what}" +
                                 (f"; stderr: {tail}" if tail else ""))
        return PolicyFailure("crashed", f"the policy process exited (code {code})" +
                             (f"; stderr: {tail}" if tail else ""))

    def _wait_exit(self) -> int | None:
        try:
            return self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.kill()
            return self.proc.returncode

    def kill(self) -> None:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        self.proc.wait()
        self._drain.join(timeout=5)

    def close(self) -> None:
        """Ask the process to stop, then make sure it has."""
        if self.proc.poll() is None:
            try:
                assert self.proc.stdin is not None
                write_all(self.proc.stdin.fileno(), encode({"op": "close"}),
                          time.monotonic() + 1)
                self.proc.wait(timeout=5)
            except (ProtocolError, subprocess.TimeoutExpired):
                pass
        self.kill()
        for stream in (self.proc.stdin, self.proc.stdout, self.proc.stderr):
            if stream is not None:
                stream.close()
        shutil.rmtree(self._root, ignore_errors=True)


class SandboxedPolicy(Policy):
    """The evaluator's handle on a policy that runs in a sandbox.

    It is a :class:`~ltbench.core.policy.Policy` like any other (the runner and
    the probe drive it unchanged), but every call crosses the pipe, every
    action is checked (shape ``(num_envs, 16)``, finite) and every failure
    raises :class:`PolicyFailure`. ``episode_limit`` (default the limits'
    ``episode_s``, ``None`` for none) caps the policy time between two
    resets.
    """

    def __init__(self, folder: Path, entry_point: str, weights: Sequence[str], *, task: str,
                 observation_space: Any, num_envs: int, seed: int | None, control_hz: float,
                 obs_mode: str, limits: SandboxLimits) -> None:
        super().__init__(num_envs)
        self.limits = limits
        self.episode_limit: float | None = limits.episode_s
        self.spent_s = 0.0
        self.process = PolicyProcess(folder, entry_point, limits)
        try:
            built, _ = self.process.request({
                "op": "build", "task": task, "num_envs": num_envs, "seed": derived_seed(seed),
                "weights": list(weights), "observation_space": space_to_json(observation_space),
                "control_hz": control_hz, "obs_mode": obs_mode,
            }, None, limits.load_s)
        except PolicyFailure:
            self.process.close()
            raise
        self.context_length = int(built["context_length"])
        self.metadata = PolicyMetadata(name=str(built["name"]),
                                       parameter_count=int(built["parameter_count"]))

    def _timeout(self) -> tuple[float, str]:
        if self.episode_limit is None:
            return self.limits.step_s, "step"
        left = self.episode_limit - self.spent_s
        if left <= 0:
            raise self._episode_over()
        return (self.limits.step_s, "step") if self.limits.step_s <= left else (left, "episode")

    def _episode_over(self) -> PolicyFailure:
        self.process.kill()
        return PolicyFailure("timeout", f"the episode's policy time passed its limit of "
                                        f"{self.episode_limit:g} s (timed out)")

    def _call(self, header: dict[str, Any], arrays: dict[str, np.ndarray] | None,
              ) -> dict[str, np.ndarray]:
        timeout, which = self._timeout()
        start = time.perf_counter()
        try:
            _, out = self.process.request(header, arrays, timeout)
        except PolicyFailure as failure:
            if failure.kind == "timeout" and which == "episode":
                raise self._episode_over() from None
            if failure.kind == "timeout":
                raise PolicyFailure("timeout", f"one step took more than the per-step limit of "
                                               f"{timeout:g} s (timed out)") from None
            raise
        finally:
            self.spent_s += time.perf_counter() - start
        return out

    def _reset(self, mask: BoolMask, seeds: Sequence[int | None] | None) -> None:
        self.spent_s = 0.0
        derived = [derived_seed(s) for s in seeds] if seeds is not None else None
        self._call({"op": "reset", "mask": [bool(m) for m in mask], "seeds": derived}, None)

    def _send_obs(self, obs: ObsBatch, chunk: bool) -> np.ndarray:
        arrays = {k: np.asarray(v) for k, v in obs.items() if k != "instruction"}
        header = {"op": "act", "chunk": chunk,
                  "instruction": [str(s) for s in obs.get("instruction", ())]}
        out = self._call(header, arrays)
        if "action" not in out:
            raise PolicyFailure("protocol", "the policy's answer holds no action")
        return out["action"]

    def act(self, obs: ObsBatch) -> ActionBatch:
        action = self._send_obs(obs, chunk=False)
        check_actions(action, (self.num_envs, ACTION_DIM), self.process)
        return action.astype(np.float32)

    def act_chunk(self, obs: ObsBatch) -> np.ndarray:
        """The policy's action chunk ``(num_envs, H, 16)`` (its single action as
        a chunk of one when it has no ``act_chunk``), as the probe reads it."""
        chunk = self._send_obs(obs, chunk=True)
        if chunk.ndim != 3:
            self.process.kill()
            raise PolicyFailure("bad_action", f"an action chunk must have shape "
                                              f"({self.num_envs}, H, {ACTION_DIM}), got "
                                              f"{chunk.shape}")
        check_actions(chunk, (self.num_envs, chunk.shape[1], ACTION_DIM), self.process)
        return chunk.astype(np.float64)

    def close(self) -> None:
        self.process.close()


def check_actions(action: np.ndarray, shape: tuple[int, ...], process: PolicyProcess) -> None:
    """Raise :class:`PolicyFailure` (``bad_action``) unless ``action`` is a finite
    float array of ``shape``."""
    problem = ""
    if action.shape != shape:
        problem = f"an action batch must have shape {shape}, got {action.shape}"
    elif not np.issubdtype(action.dtype, np.floating):
        problem = f"actions must be floats, got dtype {action.dtype}"
    elif not np.all(np.isfinite(action)):
        bad = np.argwhere(~np.isfinite(action))[:5].tolist()
        problem = f"actions must be finite; NaN or inf at indices {bad}"
    if problem:
        process.kill()
        raise PolicyFailure("bad_action", problem)
