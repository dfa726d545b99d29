"""``ltbench sweep``: policies x tasks x modes x perturbations x context lengths x
training seeds, each cell trained (or taken from the checkpoint cache) and
evaluated, one results-CSV row per episode (DESIGN 7).

A sweep is a TOML file or the same keys as flags (a flag overrides the file)::

    preset = "tiny"                      # tiny | small | paper
    policies = ["robottt", "gdn", "single_step", "expert"]
    tasks = ["Relay-v0"]
    modes = ["language"]                 # a task/mode pair the task lacks is skipped
    perturbations = ["none"]             # "none" (no perturbation) or hook names
    context_lengths = [4, 16, 64]        # default: the preset's
    train_seeds = [0]                    # default: range(preset.training_seeds)
    episodes = 20                        # per cell; default: the preset's
    steps = 800                          # training steps; default: the preset's plan
    out = "sweep_out"
    backend = "local"                    # or "ray" (with address = "ray://..." or "auto")
    workers = 2

    [variants.robottt_linear]            # a policy under its own label (the
    policy = "robottt"                   # results' policy column), with options
    policy_options = { fast_model = "linear" }

Cells: a sequence policy (a registered policy not in
:data:`~ltbench.core.policy.FIXED_CONTEXT`) gets one cell per context length
and training seed; single_step, history and oracle_stage one per training
seed (context as ``FIXED_CONTEXT`` says);
random and expert, which are not trained, one in all (``train_seed`` empty).
Every cell plays the same evaluation seeds, ``eval_seed .. eval_seed +
episodes - 1`` (evaluation seeds never overlap collection seeds), on the
``split`` configurations (default ``test``).

Checkpoints are cached under ``$LTBENCH_CACHE/checkpoints`` (default
``~/.cache/ltbench``), one folder per :class:`~.spec.Training`, named by a
hash of everything that decides it: policy and its options, task, preset,
context length, post-training context, training seed, observation mode,
training steps, the training data, the checkpoint it starts from, and the
code version (:func:`~.versions.code_version`: ltbench's version and a hash
of the source that trains). A folder counts once its ``sweep_training.json`` is written,
after training; training holds an ``flock`` on the key, so two sweeps (or
two workers) never train the same key at once.

Results: ``OUT/results.csv`` through :func:`ltbench.core.results.append_rows`
(one atomic append per episode). A rerun reads the rows already there and
plays only the missing episodes (a row's key is :data:`ltbench.core.results.KEY_COLUMNS`;
``config`` is left out of the match because the environment draws it from
the evaluation seed), so a killed sweep resumes with nothing lost and
nothing counted twice. Rows from several machines merge by concatenation:
``cat`` their CSVs without the second header (``tail -n +2 b.csv >>
a.csv``), or pass them all to ``ltbench report``, which counts each episode
key once.

Beside the CSV, ``OUT/cells.jsonl`` records, per cell and run, which
process ran it (backend, pid, hostname and, under Ray, the worker and node
id and that the process was a Ray worker), whether it trained or reused the
cache, and its error if it failed: a failing cell is recorded and the sweep
goes on (exit code 1 at the end). ``OUT/sweeps.jsonl`` records each run
of a sweep into the folder: its specification, cells, backend and code
version.

Backends: ``local`` (default), a :class:`concurrent.futures.ProcessPoolExecutor`
of ``spawn``-started workers that die with the parent (``PR_SET_PDEATHSIG``
where Linux offers it, and a thread that polls ``os.getppid()``
everywhere), each writing its rows as episodes finish; and ``ray``, one Ray
task per training, whose rows travel to the driver one by one as their
episodes end (on a Ray queue), and the driver writes them (Ray workers may
sit on other machines), so a killed worker loses none of the episodes it
played. Without ``--address`` Ray starts a
local instance on loopback (``127.0.0.1``, no dashboard, usage stats off);
when Ray is already initialised in the process the sweep uses that
instance and leaves it running.

Probes: with ``probe = true`` every trained cell also runs the memory
probe, once per checkpoint: :data:`~.spec.PROBE_ENTRY` (``ltbench.evaluation.probe:run_probe``)
is called with the keyword arguments it declares among ``task``,
``checkpoint``, ``mode``, ``obs_mode``, ``control_hz``, ``preset``,
``context_length``, ``seed`` (the cell's first evaluation seed),
``train_seed`` and ``episodes`` (``probe_episodes``, when set). Its result
(a mapping, or an object with a ``document`` mapping) is written to
``OUT/probes/<training>.json`` and named in ``cells.jsonl``; a probe that
raises is recorded there as ``{"error": ...}`` and evaluation goes on, and
a rerun probes only checkpoints without a file. When the entry cannot be
imported, a sweep that asks for probes is refused before it starts
(:func:`~.spec.probe_available` says whether it can).

The package, in the order a sweep goes through it: :mod:`.spec` (the sweep,
its variants, cells and trainings; the TOML keys), :mod:`.versions` (the
code versions in the cache keys), :mod:`.cache` (checkpoints, datasets and
takeover plans, each made once under a lock), :mod:`.jobs` (what a worker
does: train, probe, evaluate, write), :mod:`.backends` (the local pool and
Ray), :mod:`.run` (the driver: :func:`~.run.run_sweep`) and :mod:`.costs`
(the dry run). ``ltbench sweep`` is :mod:`ltbench.cli.sweep`.
"""
