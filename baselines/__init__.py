"""Baseline policies (single-step, history, Gated DeltaNet, KV transformer, oracle stage).

Empty until the policy-stack issues land; they register through the
``ltbench.policies`` entry-point group.
"""
