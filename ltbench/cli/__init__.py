"""The ``ltbench`` command line (:mod:`ltbench.cli.main`) and the argument
types its subcommands share (:mod:`ltbench.cli.arguments`)."""
