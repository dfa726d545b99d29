"""The leaderboard: submissions, validation, sandboxed evaluation, rendering (DESIGN 8).

- :mod:`ltbench.leaderboard.submission`: the ``submission.toml`` schema and the checks
  that refuse a folder before anything of it runs;
- :mod:`ltbench.leaderboard.sandbox` (with :mod:`ltbench.leaderboard.protocol` and the
  sandboxed side, :mod:`ltbench.leaderboard.child`): the policy in a subprocess with
  no network, a read-only filesystem, no privileges and resource limits,
  behind the ordinary :class:`ltbench.core.policy.Policy` interface;
- :mod:`ltbench.leaderboard.evaluate`: ``ltbench submit``, the episodes, probe and
  latency of every registered task on the test split, written as an entry;
- :mod:`ltbench.leaderboard.build`: ``ltbench leaderboard build``, Markdown, a static
  HTML page and the context-scaling plot;
- :mod:`ltbench.leaderboard.weights`: a checkpoint of ``ltbench train`` as one
  safetensors file, and the ready-made submission factory that loads it;
- :mod:`ltbench.leaderboard.references`: ``ltbench leaderboard reference``, the
  expert, random and privileged learned policies evaluated in-process
  beside the submissions.

The CLI commands come in through the ``ltbench.commands`` entry-point group
(:func:`ltbench.leaderboard.cli.register`), so the core never imports this package.
"""
