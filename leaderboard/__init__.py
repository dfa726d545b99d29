"""The leaderboard: submissions, validation, sandboxed evaluation, rendering (DESIGN 8).

- :mod:`leaderboard.submission`: the ``submission.toml`` schema and the checks
  that refuse a folder before anything of it runs;
- :mod:`leaderboard.sandbox` (with :mod:`leaderboard.protocol` and the
  sandboxed side, :mod:`leaderboard.child`): the policy in a subprocess with
  no network, a read-only filesystem, no privileges and resource limits,
  behind the ordinary :class:`ltbench.core.policy.Policy` interface;
- :mod:`leaderboard.evaluate`: ``ltbench submit``, the episodes, probe and
  latency of every registered task on the test split, written as an entry;
- :mod:`leaderboard.build`: ``ltbench leaderboard build``, Markdown, a static
  HTML page and the context-scaling plot;
- :mod:`leaderboard.weights`: a checkpoint of ``ltbench train`` as one
  safetensors file, and the ready-made submission factory that loads it;
- :mod:`leaderboard.references`: ``ltbench leaderboard reference``, the
  expert, random and privileged learned policies evaluated in-process
  beside the submissions.

The CLI commands come in through the ``ltbench.commands`` entry-point group
(:func:`leaderboard.cli.register`), so the core never imports this package.
"""
