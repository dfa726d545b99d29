"""The sandboxed side: load a submission's policy and serve it over the pipe.

Run by :mod:`ltbench.leaderboard.sandbox` as ``python -I -m ltbench.leaderboard.child
FOLDER ENTRY_POINT`` inside the sandbox (own network and mount namespaces,
a read-only filesystem but for a scratch folder, no capabilities, resource
limits). ``FOLDER`` is the staged copy of the submission; it goes first on
``sys.path``, so the entry point's module is imported from it.

Standard output is the protocol pipe, so the policy's own prints are sent
to standard error (which the evaluator keeps the end of, for messages).
The process first says ``ready`` (before any submission code runs: a
failure before it is the sandbox's, not the policy's). Requests, in order:
one ``build``, then ``reset`` and ``act`` (any number),
then ``close``. An exception from the policy is answered with an ``error``
message naming it, and the process ends: its state is unknown from then on.
"""

from __future__ import annotations

import os
import sys
import traceback
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from ltbench.leaderboard.protocol import (
    ProtocolError,
    read_message_blocking,
    space_from_json,
    write_message,
)


def _describe(err: BaseException, folder: Path) -> str:
    """``OSError: [Errno 101] Network is unreachable (policy.py:14 in act)``: the
    exception and the last line of the submission's own code it passed."""
    frames = traceback.extract_tb(err.__traceback__)
    own = [f for f in frames if Path(f.filename).is_relative_to(folder)]
    where = ""
    if own or frames:
        last = (own or frames)[-1]
        where = f" ({Path(last.filename).name}:{last.lineno} in {last.name})"
    return f"{type(err).__name__}: {err}{where}"


def _build(folder: Path, entry_point: str, request: dict[str, Any]) -> Any:
    import importlib

    from ltbench.core.policy import Policy

    module_name, _, attr = entry_point.partition(":")
    factory = getattr(importlib.import_module(module_name), attr)
    policy = factory(
        task=request["task"], num_envs=int(request["num_envs"]), seed=request["seed"],
        weights=[folder / w for w in request["weights"]],
        observation_space=space_from_json(request["observation_space"]),
        control_hz=float(request["control_hz"]), obs_mode=request["obs_mode"],
    )
    if not isinstance(policy, Policy):
        raise TypeError(f"the factory {entry_point} returned {type(policy).__name__}, "
                        "not an ltbench.core.policy.Policy")
    if policy.num_envs != int(request["num_envs"]):
        raise ValueError(f"the policy was asked for num_envs={request['num_envs']} "
                         f"and has {policy.num_envs}")
    return policy


def _act(policy: Any, header: dict[str, Any], arrays: dict[str, np.ndarray]) -> np.ndarray:
    obs: dict[str, Any] = dict(arrays)
    obs["instruction"] = tuple(header["instruction"])
    if header.get("chunk"):
        act_chunk = getattr(policy, "act_chunk", None)
        if act_chunk is not None:
            return np.asarray(act_chunk(obs))
        return np.asarray(policy.act(obs))[:, None]  # a chunk of one action
    return np.asarray(policy.act(obs))


def serve(folder: Path, entry_point: str, inbox: BinaryIO, outbox: BinaryIO) -> int:
    policy: Any = None
    while True:
        try:
            header, arrays = read_message_blocking(inbox)
        except ProtocolError:
            return 0  # the evaluator went away
        op = header["op"]
        try:
            if op == "build":
                policy = _build(folder, entry_point, header)
                meta = getattr(policy, "metadata", None)
                write_message(outbox, {
                    "op": "built", "context_length": int(getattr(policy, "context_length", 1)),
                    "name": str(getattr(meta, "name", "")),
                    "parameter_count": int(getattr(meta, "parameter_count", 0) or 0)})
            elif op == "reset":
                policy.reset(np.asarray(header["mask"], bool), header["seeds"])
                write_message(outbox, {"op": "ok"})
            elif op == "act":
                write_message(outbox, {"op": "action"}, {"action": _act(policy, header, arrays)})
            elif op == "close":
                return 0
            else:
                raise ValueError(f"unknown request {op!r}")
        except MemoryError as err:
            write_message(outbox, {"op": "error", "kind": "memory",
                                   "message": _describe(err, folder)})
            return 1
        except Exception as err:
            traceback.print_exc()
            write_message(outbox, {"op": "error", "kind": "raised",
                                   "message": _describe(err, folder)})
            return 1


def main(argv: list[str]) -> int:
    folder, entry_point = Path(argv[1]), argv[2]
    inbox = os.fdopen(os.dup(0), "rb")
    outbox = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # the policy's prints go to stderr, never into the protocol
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    write_message(outbox, {"op": "ready"})  # the sandbox is up; the submission runs next
    sys.path.insert(0, str(folder))
    return serve(folder, entry_point, inbox, outbox)


if __name__ == "__main__":
    sys.exit(main(sys.argv))
