"""The trainer under ``torchrun``: two CPU ranks (gloo, loopback) train as one."""

from __future__ import annotations

import importlib.util
import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file

from ltbench.learning.model import PolicyModel
from ltbench.learning.train import (
    RANK_STREAM,
    batch_tensors,
    learning_rate,
    sequence_loss,
    set_trainable,
)

COMMON = textwrap.dedent('''
    """What the ranks and the test's single-process reference share."""
    import numpy as np
    import torch

    from ltbench.learning.loader import SequenceBatch
    from ltbench.learning.model import ModelConfig
    from ltbench.learning.train import TrainConfig

    CFG = ModelConfig(d_model=16, n_blocks=1, n_heads=2, chunk=4, n_objects=0)
    TRAIN = TrainConfig(steps=2, lr=1e-2, warmup=0, segment=4, seed=3)


    class Carry(torch.nn.Module):
        """A temporal layer whose state runs across the truncated-BPTT segments."""

        def __init__(self, cfg):
            super().__init__()
            self.mix = torch.nn.Linear(cfg.d_model, cfg.d_model)

        def initial_state(self, batch, device):
            return torch.zeros(batch, 1, 1, device=device)

        def forward(self, x, state, episode_start):
            outs = []
            for t in range(x.shape[1]):
                keep = (~episode_start[:, t]).float()[:, None, None]
                state = state * keep + x[:, t].abs().mean(dim=(1, 2), keepdim=True)
                outs.append(self.mix(x[:, t]) * state)
            return torch.stack(outs, dim=1), state


    def batches(rank):
        """Rank ``rank``'s synthetic batches (two sequences of eight steps)."""
        rng = np.random.default_rng(7 + rank)
        b, t, h = 2, 8, 4
        while True:
            start = np.zeros((b, t), bool)
            start[:, 0] = True
            yield SequenceBatch(
                obs={"proprio": rng.normal(size=(b, t, 2, 9)).astype(np.float32),
                     "phase": np.zeros((b, t), np.int64), "instruction": ["tap pad a"] * b},
                actions=rng.uniform(-1, 1, (b, t, h, 16)).astype(np.float32),
                action_mask=np.ones((b, t, h), bool), loss_mask=np.ones((b, t), bool),
                episode_start=start, valid=np.ones((b, t), bool),
                stage=np.zeros((b, t), np.int64))
''')

SCRIPT = textwrap.dedent('''
    """One rank: the tiny sequence model, two steps through ltbench.learning.train.train."""
    import json
    import sys
    from pathlib import Path

    import torch
    from ddp_common import CFG, TRAIN, Carry, batches
    from safetensors.torch import save_file

    from ltbench.learning import distributed
    from ltbench.learning.learned import PolicySpec
    from ltbench.learning.model import PolicyModel
    from ltbench.learning.train import train

    out = Path(sys.argv[1])
    assert distributed.init_from_env(), "expected a torchrun process group"
    rank = distributed.rank()
    torch.manual_seed(100 + rank)  # replicas start apart: DDP must broadcast rank 0's
    model = PolicyModel(CFG, temporal_factory=Carry)
    model.norm_action.mean.fill_(0.1 * rank)  # and its buffers
    save_file({k: v.clone().contiguous() for k, v in model.state_dict().items()},
              str(out / f"init{rank}.safetensors"))
    losses = train(model, batches(rank), TRAIN, PolicySpec(name="ddp_probe", model=CFG),
                   out=out / f"ckpt{rank}", progress=False)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()},
              str(out / f"final{rank}.safetensors"))
    (out / f"losses{rank}.json").write_text(json.dumps(losses))
''')


def reference(common: Any, init: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """One process doing what two ranks should: each step, the mean of both
    ranks' gradients (their own batches, their own noise streams)."""
    model = PolicyModel(common.CFG, temporal_factory=common.Carry)
    model.load_state_dict(init)
    cfg = common.TRAIN
    params = set_trainable(model, cfg.trainable)
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    streams = [common.batches(r) for r in range(2)]
    gens = [torch.Generator().manual_seed(cfg.seed + r * RANK_STREAM) for r in range(2)]
    for step in range(cfg.steps):
        for group in opt.param_groups:
            group["lr"] = learning_rate(step, cfg)
        opt.zero_grad(set_to_none=True)
        for stream, gen in zip(streams, gens, strict=True):
            sequence_loss(model, batch_tensors(next(stream), model), cfg, gen)
        for p in params:
            if p.grad is not None:  # the object encoder has none: no objects here
                p.grad /= 2
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
    return model.state_dict()


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_two_gloo_ranks_train_two_steps_and_end_identical(tmp_path: Path) -> None:
    (tmp_path / "ddp_common.py").write_text(COMMON)
    script = tmp_path / "rank.py"
    script.write_text(SCRIPT)
    env = {**os.environ, "MASTER_ADDR": "127.0.0.1", "GLOO_SOCKET_IFNAME": "lo",
           "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1",
           "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(free_port()), str(script), str(tmp_path)]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-4000:]

    init = [load_file(str(tmp_path / f"init{r}.safetensors")) for r in range(2)]
    final = [load_file(str(tmp_path / f"final{r}.safetensors")) for r in range(2)]
    assert not torch.equal(init[0]["action_in.weight"], init[1]["action_in.weight"])
    assert final[0].keys() == final[1].keys()
    for key in final[0]:
        assert torch.equal(final[0][key], final[1][key]), key
    # trained from rank 0's start, the buffers included
    assert torch.equal(final[1]["norm_action.mean"], init[0]["norm_action.mean"])
    changed = [k for k in final[0] if not torch.equal(final[0][k], init[0][k])]
    assert "action_in.weight" in changed and "blocks.0.temporal.mix.weight" in changed
    # the replicas took the steps of the averaged gradient, segments and all
    spec = importlib.util.spec_from_file_location("ddp_common", tmp_path / "ddp_common.py")
    assert spec is not None and spec.loader is not None
    common = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(common)
    expected = reference(common, init[0])
    for key in final[0]:
        got, want = final[0][key], expected[key]
        if key.endswith("in_proj_bias"):
            # the key bias's true gradient is 0 (softmax ignores a shift shared by
            # all keys): Adam's first step blows its rounding noise up to ~lr
            d = common.CFG.d_model
            got, want = torch.cat([got[:d], got[2 * d:]]), torch.cat([want[:d], want[2 * d:]])
        torch.testing.assert_close(got, want, rtol=0, atol=1e-6, msg=key)
    losses = [json.loads((tmp_path / f"losses{r}.json").read_text()) for r in range(2)]
    assert len(losses[0]) == 2 and losses[0] == losses[1]  # the mean over ranks
    assert (tmp_path / "ckpt0" / "model.safetensors").exists()
    assert (tmp_path / "ckpt0" / "train_state.json").exists()
    assert not (tmp_path / "ckpt1").exists()
