"""Evaluation: episode rollouts (one env at a time or batched), expert-prefix
takeovers, the memory probe, the aliasing audit and stage probe, the soak."""
