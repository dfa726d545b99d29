"""RoboTTT: the test-time-training temporal layer and policy.

Empty until the RoboTTT issue lands; it registers through the
``ltbench.policies`` entry-point group.
"""
