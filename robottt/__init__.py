"""RoboTTT: the test-time-training temporal layer and policy (DESIGN 6).

- :mod:`ltbench.robottt.ttt`: :class:`~ltbench.robottt.ttt.TTTLayer`, a TTT layer across
  timesteps (two-layer GeLU MLP or linear fast model, analytic inner
  gradient, learned ``W0`` and inner learning rate, RoPE on the timestep
  index), and its ``temporal_factory``;
- :mod:`ltbench.robottt.policy`: ``make``, the ``robottt`` entry point of the
  ``ltbench.policies`` group, and ``init_from_single_step``.
"""

from ltbench.robottt.policy import init_from_single_step, make
from ltbench.robottt.ttt import TTTLayer, temporal_name, ttt_factory

__all__ = ["TTTLayer", "init_from_single_step", "make", "temporal_name",
           "ttt_factory"]
