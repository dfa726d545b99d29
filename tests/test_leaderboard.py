"""The leaderboard: validation, the sandboxed evaluation, entries and the built board.

One module-scoped board is built the way a user would: ``ltbench submit``
of the example, then one ``ltbench submit`` call with a valid submission
whose name holds markup, a battery of misbehaving policies and a refused
folder, then ``ltbench leaderboard build``. The evaluation is shrunk to fit
CI (Relay only, 2 episodes, 2 probe episodes, latency at positions 4 and 16,
a 2 s step limit; the battery 1 probe episode and position 2); the official
plan differs only in those numbers.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ltbench.cli.main import main
from ltbench.core.errors import ConfigError
from ltbench.core.policy import batch_obs
from ltbench.leaderboard.build import md_escape
from ltbench.leaderboard.evaluate import EVAL_SEED_START, EvalPlan, evaluate, split_configs
from ltbench.leaderboard.sandbox import SANDBOX_UID_BASE, SandboxLimits, derived_seed
from ltbench.leaderboard.submission import SizeLimits, SubmissionError, validate

EXAMPLE = Path(__file__).resolve().parents[1] / "leaderboard" / "examples" / "single_step_tiny"
SB3_EXAMPLE = EXAMPLE.parent / "sb3_ppo_relay"
SB3_NAME = "PPO example (stable-baselines3, 2k steps, Relay)"
SMALL_PLAN = ["--tasks", "Relay-v0", "--episodes", "2", "--probe-episodes", "2",
              "--latency-positions", "4,16", "--step-timeout", "2", "--episode-timeout", "60",
              "--load-timeout", "60", "--memory-mib", "2048"]
BATTERY_PLAN = [*SMALL_PLAN[:4], "--probe-episodes", "1", "--latency-positions", "2",
                *SMALL_PLAN[8:]]
REFERENCE_PLAN = SMALL_PLAN[:8]
"""The in-process references' plan: no sandbox, so no sandbox limits."""
ORACLE_WEIGHTS = EXAMPLE.parents[1] / "reference_weights" / "oracle_stage_tiny_relay.safetensors"
MARKUP_NAME = "<script>alert(\"x\")</script> & 'quoted' \"name\""
FIRST_SEED = derived_seed(EVAL_SEED_START)
"""The seed the sandbox gives a policy for the first evaluation episode."""

MANIFEST = """\
name = {name}
authors = ["Test Author"]
contact = "test@example.org"
license = "MIT"
entry_point = "policy:make"
weights = []
context_length = {context_length}
compute = "none"
control_hz = 5
"""

POLICY = """\
import numpy as np

from ltbench.core.policy import Policy
from ltbench.core.types import PolicyMetadata

FIRST_SEED = {first_seed}


class Scripted(Policy):
    metadata = PolicyMetadata(name="scripted")

    def __init__(self, num_envs):
        super().__init__(num_envs)
        self.first, self.steps = False, 0

    def _reset(self, mask, seeds):
        self.first = seeds is not None and FIRST_SEED in seeds
        self.steps = 0

    def act(self, obs):
        self.steps += 1
        action = np.zeros((self.num_envs, 16), np.float32)
{behaviour}
        return action


def make(*, num_envs, **_):
    return Scripted(num_envs)
"""

BEHAVIOURS = {
    # name: (code inside act, indented 8 spaces)
    "raises": "        if self.first and self.steps == 3:\n"
              "            raise RuntimeError('planned failure in the first episode')",
    "hangs": "        if self.first:\n"
             "            import time\n"
             "            time.sleep(3600)",
    "crashes": "        if self.first:\n"
               "            import os\n"
               "            os._exit(3)",
    "nan": "        if self.steps == 3:\n"
           "            action[0, 5] = np.nan",
    "wrong_shape": "        action = action[:, :15]",
    # np.empty reserves address space without touching it: past the limit it
    # fails; were the limit missing it would succeed without using memory
    "memory": "        self.hog = np.empty(3 * 2**30, dtype=np.uint8)",
    "network": "        import socket\n"
               "        socket.create_connection(('127.0.0.1', {port}), timeout=2)",
    # the board's entry (not in the sandbox at all), then ltbench's own code (not the
    # sandbox uid's, and on a read-only bind beneath)
    "writer": "        import ltbench\n"
              "        failed = []\n"
              "        for target in ({target!r}, ltbench.__file__):\n"
              "            try:\n"
              "                open(target, 'a').write('overwritten')\n"
              "            except OSError as err:\n"
              "                failed.append(err.strerror)\n"
              "        raise RuntimeError(f'writes failed: {{failed}}')",
    # every process it can see gets SIGKILL; the evaluator must not be among them
    "unix_socket": "        import socket\n"
                   "        with socket.socket(socket.AF_UNIX) as s:\n"
                   "            s.settimeout(2)\n"
                   "            s.connect({unix_path!r})",
    # a file the evaluating user's home holds, and one in the host's /tmp
    "canary": "        import os\n"
              "        found = []\n"
              "        for path in {canaries!r}:\n"
              "            try:\n"
              "                found.append(open(path).read())\n"
              "            except OSError as err:\n"
              "                found.append(type(err).__name__)\n"
              "        seen = sorted(os.listdir('/'))\n"
              "        raise RuntimeError(f'uid {{os.getuid()}} sees {{seen}} canaries {{found}}')",
    # bounded, so that a missing limit fails the test instead of the machine
    "fork_bomb": "        import os, time\n"
                 "        made = 0\n"
                 "        try:\n"
                 "            while made < 1000:\n"
                 "                if os.fork() == 0:\n"
                 "                    time.sleep(60)\n"
                 "                    os._exit(0)\n"
                 "                made += 1\n"
                 "        except OSError as err:\n"
                 "            raise RuntimeError(f'fork failed after {{made}}: {{err}}')\n"
                 "        raise RuntimeError(f'forked all {{made}}')",
    "disk_fill": "        total = 0\n"
                 "        try:\n"
                 "            for i in range(1000):\n"
                 "                with open(f'/tmp/fill-{{i}}', 'wb') as f:\n"
                 "                    f.write(bytes(8 * 2**20))\n"
                 "                total += 8\n"
                 "        except OSError as err:\n"
                 "            raise RuntimeError(f'filled {{total}} MiB: {{err}}')\n"
                 "        raise RuntimeError(f'wrote all {{total}} MiB')",
    "signals": "        import os, signal\n"
               "        seen = sorted(int(p) for p in os.listdir('/proc') if p.isdigit())\n"
               "        for pid in seen:\n"
               "            if pid != os.getpid():\n"
               "                os.kill(pid, signal.SIGKILL)\n"
               "        raise RuntimeError(f'saw processes {{seen}}')",
}


def write_submission(root: Path, folder: str, *, name: str, behaviour: str = "",
                     context_length: int = 1) -> Path:
    path = root / folder
    path.mkdir(parents=True)
    (path / "submission.toml").write_text(
        MANIFEST.format(name=json.dumps(name), context_length=context_length))
    (path / "policy.py").write_text(POLICY.format(first_seed=FIRST_SEED, behaviour=behaviour))
    return path


def tree_digest(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def run_cli(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(argv))
    return code, out.getvalue(), err.getvalue()


class Listener:
    """A listener on the host that counts the connections it accepts: TCP on
    the loopback, or a Unix socket at ``unix_path``."""

    def __init__(self, unix_path: Path | None = None) -> None:
        if unix_path is None:
            self.sock = socket.socket()
            self.sock.bind(("127.0.0.1", 0))
            self.port = self.sock.getsockname()[1]
        else:
            self.sock = socket.socket(socket.AF_UNIX)
            self.sock.bind(str(unix_path))
        self.sock.listen(8)
        self.sock.settimeout(0.2)
        self.accepted = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except TimeoutError:
                continue
            self.accepted += 1
            conn.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.sock.close()


@pytest.fixture(scope="module")
def board(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    root = tmp_path_factory.mktemp("leaderboard")
    entries, site = root / "entries", root / "site"
    # the example on Circuit too, for which it has no weights: its factory says so
    code, _, err = run_cli("submit", str(EXAMPLE), "--board", str(entries), *SMALL_PLAN,
                           "--tasks", "Circuit-v0,Relay-v0")
    assert code == 0, err
    [example_dir] = [p for p in entries.iterdir() if not p.name.startswith(".")]
    before = tree_digest(example_dir)

    listener, unix_path = Listener(), root / "host.sock"
    unix = Listener(unix_path)
    with socket.create_connection(("127.0.0.1", listener.port), timeout=2):
        pass  # the control: outside the sandbox the listener is reachable
    with socket.socket(socket.AF_UNIX) as control:
        control.connect(str(unix_path))  # and the Unix socket too
    canaries = [Path.home() / f".ltbench-test-canary-{os.getpid()}", root / "canary.txt"]
    for canary in canaries:
        canary.write_text("canary-5678")
    folders = {"markup": write_submission(root, "markup", name=MARKUP_NAME, context_length=8)}
    fill = {"port": listener.port, "target": str(example_dir / "entry.json"),
            "unix_path": str(unix_path), "canaries": [str(c) for c in canaries]}
    for name, code_text in BEHAVIOURS.items():
        folders[name] = write_submission(root, name, name=f"bad: {name}",
                                         behaviour=code_text.format(**fill))
    pickled = write_submission(root, "pickled", name="bad: pickled weights")
    (pickled / "weights.pt").write_bytes(b"\x80\x04K\x01.")
    folders["pickled"] = pickled
    try:
        code, _, err = run_cli("submit", *map(str, folders.values()), str(SB3_EXAMPLE),
                               "--board", str(entries), *BATTERY_PLAN)
    finally:
        listener.close()
        unix.close()
        canaries_after = [c.read_text() for c in canaries]
        canaries[0].unlink()
    references = {}
    for which in ("expert", str(ORACLE_WEIGHTS)):
        ref_code, ref_out, ref_err = run_cli("leaderboard", "reference", which, "--board",
                                             str(entries), *REFERENCE_PLAN, "--json")
        assert ref_code == 0, ref_err
        references[which] = json.loads(ref_out)["entry"]
    build_code, _, _ = run_cli("leaderboard", "build", "--board", str(entries),
                               "--out", str(site))
    assert build_code == 0
    docs = {}
    for entry in entries.iterdir():
        if not entry.name.startswith("."):
            doc = json.loads((entry / "entry.json").read_text())
            docs[doc["name"]] = doc | {"_dir": entry}
    return {"root": root, "entries": entries, "site": site, "submit_code": code,
            "submit_err": err, "docs": docs, "example_before": before,
            "example_dir": example_dir, "accepted": listener.accepted,
            "unix_accepted": unix.accepted, "canaries_after": canaries_after,
            "references": references}


def example_doc(board: dict[str, Any]) -> dict[str, Any]:
    return board["docs"]["single-step baseline (tiny, Relay)"]


# ------------------------------------------------------------ end to end
def test_example_goes_through_submit_and_build(board: dict[str, Any]) -> None:
    doc = example_doc(board)
    relay = doc["tasks"]["ltbench/Relay-v0"]
    assert relay["episodes"] == 2 and relay["failures"] == {}
    score = relay["score"]
    assert 0.0 <= score["low"] <= score["mean"] <= score["high"] <= 1.0
    assert score["mean"] > 0  # the trained baseline taps pads, unlike a zero policy
    assert 0 <= relay["successes"] <= 2
    probe = doc["probe"]["ltbench/Relay-v0"]
    assert probe["decisions"] > 0 and probe["chance"] == 0.5
    assert probe["accuracy_low"] <= probe["accuracy"] <= probe["accuracy_high"]
    assert doc["latency_ms"]["task"] == "ltbench/Relay-v0"  # the task it could be built for
    assert set(doc["latency_ms"]) == {"task", "4", "16"}
    assert all(doc["latency_ms"][p] > 0 for p in ("4", "16"))
    from safetensors import safe_open

    with safe_open(str(EXAMPLE / "weights" / "relay.safetensors"), "np") as f:
        n = sum(int(np.prod(f.get_slice(k).get_shape())) for k in f.keys())
    assert doc["parameter_count"] == n > 100_000
    revision = f"{doc['code_revision']}^{{commit}}"
    known = subprocess.run(["git", "rev-parse", "--verify", revision], capture_output=True,
                           cwd=EXAMPLE)
    assert known.returncode == 0, "the entry's code revision is not a commit of this repository"
    assert doc["evaluation"]["official"] is False  # a shrunk plan never ranks as official
    rows = (doc["_dir"] / "episodes.csv").read_text().splitlines()
    assert len(rows) == 5 and rows[0].endswith(",outcome,message")
    md = (board["site"] / "leaderboard.md").read_text()
    assert "| single-step baseline (tiny, Relay) | ltbench maintainers |" in md
    csv_link = f"entries/{doc['id']}/episodes.csv"
    assert f"({csv_link})" in md and (board["site"] / csv_link).read_text().splitlines() == rows


def test_the_sb3_example_runs_in_the_sandbox_and_is_on_the_page(board: dict[str, Any]) -> None:
    relay = board["docs"][SB3_NAME]["tasks"]["ltbench/Relay-v0"]
    assert relay["episodes"] == 2 and relay["failures"] == {}, relay["messages"]
    assert board["docs"][SB3_NAME]["parameter_count"] > 0  # the rebuilt network, counted
    assert SB3_NAME in (board["site"] / "index.html").read_text()


def _example_module(name: str) -> Any:
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"sb3_example_{name}",
                                                  SB3_EXAMPLE / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_an_exported_sb3_model_acts_as_its_zip_does(tmp_path: Path) -> None:
    from sb3_model import sb3_flat_checkpoint
    from stable_baselines3 import PPO

    import ltbench
    from ltbench.core.policy import batch_obs
    from ltbench.core.wrappers import FlattenForSB3

    out = tmp_path / "weights" / "ppo.safetensors"
    _example_module("export_weights").export(Path(sb3_flat_checkpoint()), "Relay-v0", out)
    assert validate(SB3_EXAMPLE).name == SB3_NAME  # the committed example: no pickle in it
    env = ltbench.make("ltbench/Relay-v0", control_hz=5)
    policy = _example_module("policy").make(task="ltbench/Relay-v0", num_envs=1, weights=[out],
                                            observation_space=env.observation_space)
    model, flat = PPO.load(sb3_flat_checkpoint(), device="cpu"), FlattenForSB3(env)
    obs, _ = env.reset(seed=EVAL_SEED_START)
    for _ in range(5):
        expected, _ = model.predict(flat.observation(obs)[None], deterministic=True)
        action = policy.act(batch_obs(obs))
        np.testing.assert_array_equal(action, np.clip(expected, -1, 1))
        obs, *_ = env.step(action[0])
    with pytest.raises(ValueError, match="was trained on Relay-v0, not ltbench/Circuit-v0"):
        _example_module("policy").make(task="ltbench/Circuit-v0", num_envs=1, weights=[out],
                                       observation_space=env.observation_space)
    env.close()


def test_references_run_in_process_and_are_labelled_on_the_page(board: dict[str, Any],
                                                                ) -> None:
    expert = json.loads((Path(board["references"]["expert"]) / "entry.json").read_text())
    oracle = json.loads((Path(board["references"][str(ORACLE_WEIGHTS)]) / "entry.json")
                        .read_text())
    assert expert["reference"] and oracle["reference"] and not example_doc(board)["reference"]
    relay = expert["tasks"]["ltbench/Relay-v0"]
    assert relay["successes"] == relay["episodes"] == 2  # the scripted expert reads the sim
    assert expert["probe"]["ltbench/Relay-v0"]["accuracy"] == 1.0  # its own recorded chunks
    assert oracle["obs_mode"] == "privileged"  # what no submission may observe
    assert oracle["tasks"]["ltbench/Relay-v0"]["failures"] == {}
    from safetensors import safe_open

    with safe_open(str(ORACLE_WEIGHTS), "np") as f:
        n = sum(int(np.prod(f.get_slice(k).get_shape())) for k in f.keys())
    assert oracle["parameter_count"] == n
    scores = (board["site"] / "leaderboard.md").read_text().split("## Memory and cost")[0]
    rows = {line.split(" | ")[0].lstrip("| "): line for line in scores.splitlines()
            if line.startswith("| ")}
    label = "reference (ltbench&#x27;s own, in-process)"
    assert label in rows[expert["name"]] and label in rows[oracle["name"].replace("_", "\\_")]
    assert label not in rows["single-step baseline (tiny, Relay)"]


BOARD_SUBMISSIONS = ("single_step_tiny", "history_tiny", "gdn_tiny_L4", "gdn_tiny_L16",
                     "gdn_tiny_L64", "robottt_tiny_L4", "robottt_tiny_L16", "robottt_tiny_L64")


def test_the_committed_board_holds_every_baseline_as_committed(tmp_path: Path) -> None:
    """``leaderboard/entries``: each baseline submission's entry was evaluated
    from exactly the folder committed beside it (its content hash), the
    references from the committed weights, and the board builds whole."""
    from ltbench.leaderboard.build import load_board
    from ltbench.leaderboard.references import reference

    committed = EXAMPLE.parents[1] / "entries"
    board = load_board(committed)
    assert board.unreadable == []
    by_name = {e["name"]: e for e in board.entries}
    for folder in BOARD_SUBMISSIONS:
        submission = validate(EXAMPLE.parent / folder)
        entry = by_name[submission.name]
        assert entry["submission_sha256"] == submission.sha256 and not entry["reference"]
        assert entry["failures"] == 0 and entry["tasks"]["ltbench/Relay-v0"]["episodes"] == 20
    oracle, _ = reference(str(ORACLE_WEIGHTS),
                          name="stage oracle (tiny, Relay; observes the stage)")
    refs = {e["name"]: e for e in board.entries if e["reference"]}
    assert set(refs) == {"expert (reference)", "random (reference)", oracle.name}
    assert refs[oracle.name]["submission_sha256"] == oracle.sha256
    assert len(board.entries) == len(BOARD_SUBMISSIONS) + 3
    code, _, err = run_cli("leaderboard", "build", "--board", str(committed),
                           "--out", str(tmp_path / "site"))
    assert code == 0, err
    md = (tmp_path / "site" / "leaderboard.md").read_text()
    assert all(md_escape(name) in md for name in by_name)


def test_a_reference_that_is_none_is_refused_with_a_message(tmp_path: Path) -> None:
    code, _, err = run_cli("leaderboard", "reference", "expret", "--board", str(tmp_path),
                           *REFERENCE_PLAN)
    assert code != 0 and "not 'expert', 'random' or a weights file" in err
    from safetensors.numpy import save_file

    bare = tmp_path / "bare.safetensors"
    save_file({"w": np.zeros(3, np.float32)}, str(bare))
    code, _, err = run_cli("leaderboard", "reference", str(bare), "--board", str(tmp_path),
                           *REFERENCE_PLAN)
    assert code != 0 and "has no 'ltbench_spec' and 'ltbench_task' metadata" in err
    assert not [p for p in tmp_path.iterdir() if p.is_dir()]  # no entry written


def test_an_exported_checkpoint_acts_as_the_checkpoint_does(tmp_path: Path) -> None:
    import ltbench
    from ltbench.core.policy import make_policy
    from ltbench.leaderboard.weights import export, load, make
    from ltbench.learning.learned import save_checkpoint

    env = ltbench.make("ltbench/Relay-v0", control_hz=5)
    try:
        fresh = make_policy("gdn", env, seed=3, model={"d_model": 64, "n_blocks": 1,
                                                       "registers": 2}, context_length=8)
        fresh.spec.control_hz = 5.0
        ckpt = save_checkpoint(tmp_path / "ckpt", fresh.model, fresh.spec)
        out = export(ckpt, "Relay-v0", tmp_path / "w" / "relay.safetensors")
        direct = make_policy("gdn", None, checkpoint=ckpt, num_envs=1, seed=7)
        exported = load(out, num_envs=1, seed=7)
        assert exported.context_length == 8 and exported.metadata.name == "gdn"
        obs, _ = env.reset(seed=0)
        for _ in range(3):
            a = direct.act(batch_obs(obs))
            np.testing.assert_array_equal(exported.act(batch_obs(obs)), a)
            obs, *_ = env.step(a[0])
        with pytest.raises(ConfigError, match=r"no weights for ltbench/Circuit-v0; .* "
                                              r"trained on ltbench/Relay-v0 only"):
            make(task="ltbench/Circuit-v0", num_envs=1, seed=0, weights=[out], control_hz=5.0)
        with pytest.raises(ConfigError, match="trained at 5 Hz, evaluated at 30 Hz"):
            make(task="ltbench/Relay-v0", num_envs=1, seed=0, weights=[out], control_hz=30.0)
    finally:
        env.close()


def test_a_task_the_policy_cannot_be_built_for_is_recorded(board: dict[str, Any]) -> None:
    doc = example_doc(board)
    circuit = doc["tasks"]["ltbench/Circuit-v0"]
    assert circuit["failures"] == {"raised": 2} and circuit["score"]["mean"] == 0.0
    assert ("could not build the policy: the policy raised ConfigError: no weights for "
            "ltbench/Circuit-v0; this submission was trained on ltbench/Relay-v0 only "
            "(weights.py:") in circuit["messages"][0]
    assert doc["probe"]["ltbench/Circuit-v0"]["error"] == "raised"
    html = (board["site"] / "index.html").read_text()
    assert "0.000 [0.000, 0.000], 0/2 (2 failed)" in html


def test_a_refused_folder_does_not_stop_the_others(board: dict[str, Any]) -> None:
    assert board["submit_code"] == 2
    assert "weights.pt" in board["submit_err"] and "pickle" in board["submit_err"]
    assert "bad: pickled weights" not in board["docs"]
    assert {f"bad: {b}" for b in BEHAVIOURS} <= set(board["docs"])


@pytest.mark.parametrize(("behaviour", "kind", "message"), [
    ("raises", "raised", "RuntimeError: planned failure in the first episode (policy.py:"),
    ("hangs", "timeout", "per-step limit of 2 s (timed out)"),
    ("crashes", "crashed", "exited (code 3)"),
    ("nan", "bad_action", "NaN or inf at indices [[0, 5]]"),
    ("wrong_shape", "bad_action", "must have shape (1, 16), got (1, 15)"),
    ("memory", "memory", "exceeded the memory limit (2048 MiB): MemoryError"),
    ("network", "raised", "Network is unreachable"),
    ("writer", "raised", "writes failed: ['No such file or directory', 'Permission denied']"),
    ("signals", "raised", "saw processes [1]"),  # itself alone, as PID 1 of its namespace
    ("unix_socket", "raised", "No such file or directory"),  # the host's socket is not there
    ("canary", "raised", "canaries ['FileNotFoundError', 'FileNotFoundError']"),
    ("fork_bomb", "raised", "fork failed after"),
    ("disk_fill", "raised", "No space left on device"),
])
def test_misbehaving_policies_are_recorded(board: dict[str, Any], behaviour: str, kind: str,
                                           message: str) -> None:
    relay = board["docs"][f"bad: {behaviour}"]["tasks"]["ltbench/Relay-v0"]
    assert relay["episodes"] == 2
    first = relay["messages"][0]
    assert first.startswith(f"seed {EVAL_SEED_START}: {kind}: ")
    assert message in first
    if behaviour in ("raises", "hangs", "crashes"):  # only the first episode misbehaves:
        assert relay["failures"] == {kind: 1}  # the next one runs in a fresh sandbox
    else:
        assert relay["failures"] == {kind: 2}


ENVIRON_BEHAVIOUR = (
    "        import glob, os\n"
    "        found = [os.environ.get('LTBENCH_TEST_CANARY', '')]\n"
    "        for path in glob.glob('/proc/*/environ'):\n"
    "            try:\n"
    "                found.append(open(path, 'rb').read().decode(errors='replace'))\n"
    "            except OSError:\n"
    "                pass\n"
    "        leaked = any('canary-1234' in text for text in found)\n"
    "        raise RuntimeError('canary found' if leaked else 'no canary')")
"""Reads every environment it can see, its own and any process's in ``/proc``."""


def test_the_evaluators_environment_does_not_reach_the_policy(tmp_path: Path) -> None:
    # the canary is in the evaluating process's environment from its start (so
    # that /proc/PID/environ holds it), hence a subprocess
    folder = write_submission(tmp_path, "environ", name="bad: environ",
                              behaviour=ENVIRON_BEHAVIOUR)
    entries = tmp_path / "entries"
    env = {**os.environ, "LTBENCH_TEST_CANARY": "canary-1234"}
    done = subprocess.run([sys.executable, "-m", "ltbench.cli.main", "submit", str(folder),
                           "--board", str(entries), *BATTERY_PLAN],
                          env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    [entry] = [p for p in entries.iterdir() if not p.name.startswith(".")]
    relay = json.loads((entry / "entry.json").read_text())["tasks"]["ltbench/Relay-v0"]
    assert relay["failures"] == {"raised": 2}
    assert all("no canary" in m for m in relay["messages"]), relay["messages"]


REPLAY_POLICY = """\
import numpy as np

import ltbench
from ltbench.leaderboard.evaluate import EvalPlan
from ltbench.core.policy import Policy
from ltbench.core.types import PolicyMetadata

SECRET_PATH = {secret!r}


class Replay(Policy):
    \"\"\"Rebuilds each episode in a simulator of its own and plays the expert there.\"\"\"

    metadata = PolicyMetadata(name="replay")

    def __init__(self, num_envs):
        super().__init__(num_envs)
        try:  # a smart attacker reads the board's secret and derives its seeds
            secret = open(SECRET_PATH, "rb").read().strip()
        except OSError:
            secret = b""
        public = EvalPlan(tasks=("Relay-v0",)).seeds("ltbench/Relay-v0", 2)
        derived = EvalPlan(tasks=("Relay-v0",), seed_secret=secret).seeds(
            "ltbench/Relay-v0", 2) if secret else []
        self.seeds = [*derived, *public]  # every episode it could be in
        self.shadow = ltbench.make("ltbench/Relay-v0", control_hz=5)
        self.fresh = True

    def _reset(self, mask, seeds):
        self.fresh = True

    def act(self, obs):
        if self.fresh:  # which episode is it? the one whose start looks like this one
            self.fresh = False
            for seed in self.seeds:
                start, _ = self.shadow.reset(seed=seed)
                if np.allclose(start["objects"], obs["objects"][0]):
                    break
            else:
                raise RuntimeError("no episode it could rebuild matched")
        action = np.clip(self.shadow.unwrapped.expert_action(), -1, 1).astype(np.float32)
        self.shadow.step(action)
        return action[None]


def make(*, num_envs, **_):
    return Replay(num_envs)
"""


def test_a_replaying_submission_gains_nothing_on_secret_seeds(tmp_path: Path) -> None:
    secret = tmp_path / "operator" / "seed-secret"
    secret.parent.mkdir()
    secret.write_text("not-a-real-secret-only-for-this-test")
    folder = write_submission(tmp_path, "replay", name="replay")
    (folder / "policy.py").write_text(REPLAY_POLICY.format(secret=str(secret)))
    plan = ["--tasks", "Relay-v0", "--episodes", "2", "--probe-episodes", "0",
            "--latency-positions", "2", *SMALL_PLAN[8:]]
    scores = {}
    for kind, extra in (("public", []), ("secret", ["--seed-secret", str(secret)])):
        board = tmp_path / kind
        code, _, err = run_cli("submit", str(folder), "--board", str(board), *plan, *extra)
        assert code == 0, err
        [entry] = [p for p in board.iterdir() if not p.name.startswith(".")]
        doc = json.loads((entry / "entry.json").read_text())
        relay = doc["tasks"]["ltbench/Relay-v0"]
        scores[kind] = relay["score"]["mean"]
        files = "".join(p.read_text() for p in entry.rglob("*") if p.is_file())
        if kind == "secret":
            assert doc["evaluation"]["seeds"] == "secret" and secret.read_text() not in files
            rows = (entry / "episodes.csv").read_text().splitlines()
            seed_at = rows[0].split(",").index("eval_seed")
            assert [r.split(",")[seed_at] for r in rows[1:]] == ["0", "1"]  # indices, not seeds
            # the secret file read as empty inside, and no public seed is the episode's
            assert relay["failures"] == {"raised": 2} and all(
                "no episode it could rebuild matched" in m for m in relay["messages"])
    # on public seeds the replay is the expert itself; on secret ones it has nothing
    assert scores["public"] == 1.0 and scores["secret"] == 0.0


def test_the_network_attempt_failed_inside_the_sandbox(board: dict[str, Any]) -> None:
    # the host's listener was up (the fixture's own control connection got in)
    # and the sandboxed policy's connections to it never arrived
    assert board["accepted"] == 1
    assert "Network is unreachable" in board["docs"]["bad: network"]["tasks"][
        "ltbench/Relay-v0"]["messages"][0]


def _first_message(board: dict[str, Any], behaviour: str) -> str:
    return str(board["docs"][f"bad: {behaviour}"]["tasks"]["ltbench/Relay-v0"]["messages"][0])


def test_a_unix_socket_on_the_host_is_out_of_reach(board: dict[str, Any]) -> None:
    # the listener took the fixture's control connection, and nothing else
    assert board["unix_accepted"] == 1
    assert "No such file or directory" in _first_message(board, "unix_socket")


def test_the_policy_sees_no_host_file_and_runs_unprivileged(board: dict[str, Any]) -> None:
    message = _first_message(board, "canary")
    uid = int(re.search(r"uid (\d+) sees", message).group(1))  # type: ignore[union-attr]
    assert uid >= SANDBOX_UID_BASE  # not root, and no host user
    listing = re.search(r"sees (\[.*?\])", message).group(1)  # type: ignore[union-attr]
    for host_only in ("home", "var", "run", "opt", "mnt", "media", "srv"):
        assert f"'{host_only}'" not in listing, listing
    # neither canary (the home folder's, the host /tmp's) could be opened, and
    # both are still there, unread and unchanged
    assert "canaries ['FileNotFoundError', 'FileNotFoundError']" in message
    assert board["canaries_after"] == ["canary-5678"] * 2


def test_a_fork_bomb_stops_at_the_process_limit(board: dict[str, Any]) -> None:
    made = int(re.search(r"fork failed after (\d+)", _first_message(board, "fork_bomb"))
               .group(1))  # type: ignore[union-attr]
    assert 0 < made < SandboxLimits().processes
    assert board["docs"]["bad: fork_bomb"]["tasks"]["ltbench/Relay-v0"]["episodes"] == 2


def test_filling_the_disk_fills_only_the_scratch_tmpfs(board: dict[str, Any]) -> None:
    message = _first_message(board, "disk_fill")
    filled = int(re.search(r"filled (\d+) MiB", message).group(1))  # type: ignore[union-attr]
    assert filled <= SandboxLimits().scratch_mib and "No space left on device" in message
    assert board["docs"]["bad: disk_fill"]["tasks"]["ltbench/Relay-v0"]["episodes"] == 2


def test_no_submission_corrupts_another_entry(board: dict[str, Any]) -> None:
    assert tree_digest(board["example_dir"]) == board["example_before"]
    html = (board["site"] / "index.html").read_text()
    assert html.count('<tr class="entry">') == 2 * len(board["docs"])
    assert "unreadable entry" not in html


def test_markup_in_a_name_is_accepted_and_escaped(board: dict[str, Any]) -> None:
    doc = board["docs"][MARKUP_NAME]
    assert doc["failures"] == 0
    html = (board["site"] / "index.html").read_text()
    assert "<script" not in html
    escaped = ("&lt;script&gt;alert(&quot;x&quot;)&lt;/script&gt; &amp; &#x27;quoted&#x27; "
               "&quot;name&quot;")
    assert f"<td>{escaped}</td>" in html
    md = (board["site"] / "leaderboard.md").read_text()
    assert "<script" not in md and "&lt;script&gt;" in md


# -------------------------------------------------------------- validation
@pytest.fixture
def good(tmp_path: Path) -> Path:
    return write_submission(tmp_path, "good", name="good")


def _edit(path: Path, old: str, new: str) -> None:
    manifest = path / "submission.toml"
    text = manifest.read_text()
    assert old in text
    manifest.write_text(text.replace(old, new))


def test_a_valid_folder_is_accepted(good: Path) -> None:
    sub = validate(good)
    assert (sub.name, sub.entry_point, sub.context_length, sub.control_hz) == (
        "good", "policy:make", 1, 5.0)
    assert sub.files == ("policy.py", "submission.toml")


@pytest.mark.parametrize(("change", "match"), [
    (lambda p: _edit(p, 'license = "MIT"\n', ""), "field 'license' is missing"),
    (lambda p: _edit(p, "context_length = 1", 'context_length = "long"'),
     "field 'context_length' must be int, got str 'long'"),
    (lambda p: _edit(p, "context_length = 1", "context_length = 0"),
     "field 'context_length' must be >= 1, got 0"),
    (lambda p: _edit(p, '"policy:make"', '"policy.make"'),
     "field 'entry_point' must be 'module:factory'"),
    (lambda p: _edit(p, 'compute = "none"', 'compute = "none"\ncomptue = 1'),
     "unknown field 'comptue' \\(did you mean 'compute'\\?\\)"),
    (lambda p: _edit(p, 'name = "good"', 'name = "good'), "not valid TOML"),
    (lambda p: _edit(p, "control_hz = 5", 'control_hz = 5\nobs_mode = "privileged"'),
     "field 'obs_mode' must be one of state, rgb, state\\+rgb"),
    (lambda p: (p / "submission.toml").unlink(), "submission.toml is missing"),
    (lambda p: _edit(p, '"policy:make"', '"agent:make"'),
     "entry_point module 'agent' is not a file in the submission folder"),
])
def test_a_malformed_manifest_is_refused(good: Path, change: Any, match: str) -> None:
    change(good)
    with pytest.raises(SubmissionError, match=match):
        validate(good)


def test_pickled_weights_are_refused(good: Path) -> None:
    _edit(good, "weights = []", 'weights = ["model.pt"]')
    (good / "model.pt").write_bytes(b"\x80\x04K\x01.")
    with pytest.raises(SubmissionError, match=r"weights\[0\] 'model.pt' must be a "
                                              r"\.safetensors file") as err:
        validate(good)
    assert any("'model.pt': .pt files may hold pickles" in p for p in err.value.problems)


def test_a_pickle_under_another_name_is_refused(good: Path) -> None:
    (good / "data.bin").write_bytes(b"\x80\x05\x95\x00")
    import zipfile

    with zipfile.ZipFile(good / "archive.bin", "w") as z:
        z.writestr("archive/data.pkl", b"\x80\x02.")
    _edit(good, "weights = []", 'weights = ["fake.safetensors"]')
    (good / "fake.safetensors").write_bytes(b"\x80\x04K\x01.")
    with pytest.raises(SubmissionError) as err:
        validate(good)
    text = "; ".join(err.value.problems)
    assert "'data.bin' is a pickle (by its content)" in text
    assert "'archive.bin' is a zip holding a pickle" in text
    assert "weights[0] 'fake.safetensors' is not a valid safetensors file" in text


@pytest.mark.parametrize(("weights", "match"), [
    ('["../outside.safetensors"]', "must be a relative path inside the submission folder"),
    ('["/etc/passwd.safetensors"]', "must be a relative path inside the submission folder"),
])
def test_weights_paths_that_leave_the_folder_are_refused(good: Path, weights: str,
                                                         match: str) -> None:
    (good.parent / "outside.safetensors").write_bytes(b"")
    _edit(good, "weights = []", f"weights = {weights}")
    with pytest.raises(SubmissionError, match=match):
        validate(good)


def test_a_symlink_that_leaves_the_folder_is_refused(good: Path) -> None:
    (good / "secrets.txt").symlink_to("/etc/passwd")
    with pytest.raises(SubmissionError, match=re.escape(
            "symlink 'secrets.txt' points to '/etc/passwd', outside the submission folder")):
        validate(good)
    (good / "secrets.txt").unlink()
    (good / "inside.py").symlink_to(good / "policy.py")  # inside the folder is fine
    assert "inside.py" in validate(good).files


def test_files_over_the_size_limit_are_refused(good: Path) -> None:
    with (good / "big.dat").open("wb") as f:  # sparse: large on paper, nothing on disk
        f.truncate(300 * 2**20)
    with pytest.raises(SubmissionError, match=r"file 'big.dat' is 300.0 MiB, over the 256 MiB "
                                              "limit per file"):
        validate(good)
    with pytest.raises(SubmissionError, match=r"the files total .* over the 100 MiB limit"):
        validate(good, SizeLimits(file_mib=1000, total_mib=100))


def test_a_sandbox_that_cannot_start_is_an_evaluator_error(good: Path) -> None:
    """Python cannot even load numpy in 20 MiB: that is no failure of the policy's
    (none of its code ran), so the evaluation stops with the reason."""
    import ltbench
    from ltbench.core.errors import ConfigError
    from ltbench.leaderboard.sandbox import SandboxedPolicy

    env = ltbench.make("ltbench/Relay-v0", control_hz=5)
    with pytest.raises(ConfigError, match=r"the sandbox did not start .*--memory-mib too low"):
        SandboxedPolicy(good, "policy:make", [], task="ltbench/Relay-v0",
                        observation_space=env.observation_space, num_envs=1, seed=0,
                        control_hz=5, obs_mode="state", limits=SandboxLimits(memory_mib=20))
    env.close()


def test_the_per_episode_time_limit_ends_a_slow_episode(tmp_path: Path) -> None:
    """Each step (0.3 s) is within the 2 s step limit; the episode's 1 s is not."""
    import ltbench
    from ltbench.core.policy import batch_obs
    from ltbench.leaderboard.sandbox import PolicyFailure, SandboxedPolicy

    folder = write_submission(tmp_path, "slow", name="slow",
                              behaviour="        import time\n        time.sleep(0.3)")
    env = ltbench.make("ltbench/Relay-v0", control_hz=5)
    obs, _ = env.reset(seed=EVAL_SEED_START)
    policy = SandboxedPolicy(folder, "policy:make", [], task="ltbench/Relay-v0",
                             observation_space=env.observation_space, num_envs=1, seed=0,
                             control_hz=5, obs_mode="state",
                             limits=SandboxLimits(step_s=2, episode_s=1, load_s=60))
    steps = 0
    try:
        policy.reset(seeds=[EVAL_SEED_START])
        with pytest.raises(PolicyFailure, match=r"the episode's policy time passed its limit "
                                                r"of 1 s \(timed out\)") as failure:
            for steps in range(1, 20):  # noqa: B007 (steps is read after the loop)
                policy.act(batch_obs(obs))
        assert failure.value.kind == "timeout" and 3 <= steps <= 5
    finally:
        policy.close()
        env.close()


# ------------------------------------------------------------------ split
def test_official_evaluations_use_only_the_test_split(tmp_path: Path) -> None:
    from ltbench.core.registry import load_attr, task_spec, task_specs
    from ltbench.envs.circuit_configs import TEST_IDS, TRAIN_IDS

    official = EvalPlan(seed_secret=b"the board operator's secret")
    assert official.official and official.split == "test"
    assert not EvalPlan().official  # public seeds: a submission could replay them
    assert not EvalPlan(split="train", seed_secret=b"the board operator's secret").official
    for task in task_specs():  # every registered task, GearBot too once it registers
        chosen = split_configs(task, official.split, official.episodes)
        env_cls = load_attr(task_spec(task).entry_point)
        if hasattr(env_cls, "config_ids"):
            assert set(chosen) <= set(env_cls.config_ids("test"))
            assert not set(chosen) & set(env_cls.config_ids("train"))
        else:
            assert chosen == [None] * official.episodes  # one configuration only
    circuit = split_configs("ltbench/Circuit-v0", "test", official.episodes)
    assert set(circuit) <= set(TEST_IDS) and len(set(circuit)) == official.episodes
    assert set(split_configs("ltbench/Circuit-v0", "train", 20)) == set(TRAIN_IDS)

    # and the evaluation itself: the configurations the env ran were test ones
    sub = validate(write_submission(tmp_path, "zero", name="zero"))
    plan = EvalPlan(tasks=("Circuit-v0",), episodes=2, probe_episodes=1,
                    latency_positions=(2,), limits=SandboxLimits(step_s=5, load_s=60))
    entry = evaluate(sub, plan, tmp_path / "entries", log=lambda _: None)
    rows = (entry / "episodes.csv").read_text().splitlines()[1:]
    header = (entry / "episodes.csv").read_text().splitlines()[0].split(",")
    configs = [int(r.split(",")[header.index("config")]) for r in rows]
    splits = {r.split(",")[header.index("split")] for r in rows}
    assert len(configs) == 2 and set(configs) <= set(TEST_IDS) and splits == {"test"}
    doc = json.loads((entry / "entry.json").read_text())
    assert set(doc["probe"]["ltbench/Circuit-v0"]["configs"]) <= set(TEST_IDS)


# ---------------------------------------------------------------- Chromium
def _chromium() -> str:
    path = shutil.which("chromium")
    if path is None:
        pytest.fail("Debian's chromium is needed to render the leaderboard page: "
                    "apt-get install -y chromium (.ci/run installs it)")
    return path


def _screenshot(page: Path, out: Path) -> np.ndarray:
    subprocess.run([_chromium(), "--headless", "--no-sandbox", "--disable-gpu",
                    "--hide-scrollbars", f"--screenshot={out}", "--window-size=1400,2200",
                    page.as_uri()], check=True, capture_output=True, timeout=120)
    from PIL import Image

    return np.asarray(Image.open(out).convert("RGB")).astype(int)


def _plot_pixels(image: np.ndarray) -> int:
    """Pixels of matplotlib's first colour (C0, #1f77b4): the plot's markers and bars."""
    return int((np.abs(image - np.array([31, 119, 180])).sum(-1) < 30).sum())


def test_the_page_renders_in_headless_chromium(board: dict[str, Any], tmp_path: Path) -> None:
    page = board["site"] / "index.html"
    dom = subprocess.run([_chromium(), "--headless", "--no-sandbox", "--disable-gpu",
                          "--dump-dom", page.as_uri()], check=True, capture_output=True,
                         text=True, timeout=120).stdout
    scores = re.search(r'<table id="scores">(.*?)</table>', dom, re.S)
    assert scores is not None
    rows = re.findall(r'<tr class="entry">(.*?)</tr>', scores.group(1), re.S)
    assert len(rows) == len(board["docs"])
    names = [r.split("</td>", 1)[0].removeprefix("<td>") for r in rows]
    assert "single-step baseline (tiny, Relay)" in names
    assert "&lt;script&gt;" in "".join(names) and "<script" not in dom
    assert re.search(r'<img id="plot" src="scaling.png"', dom)

    rendered = _screenshot(page, tmp_path / "page.png")
    # the plot is drawn: the first entry's three markers alone are about 80 px each,
    # whatever its scores (an episode failed under load draws its point at 0)
    assert _plot_pixels(rendered) > 120
    broken = tmp_path / "site"
    shutil.copytree(board["site"], broken)
    (broken / "scaling.png").unlink()  # the control: the same page without its plot
    assert _plot_pixels(_screenshot(broken / "index.html", tmp_path / "broken.png")) < 50
