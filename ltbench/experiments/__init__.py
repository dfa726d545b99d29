"""Experiments: sweeps of policies x tasks x context lengths (local or on
Ray), the paper's experiments reproduced, and the demo."""
