"""The foundation every other part stands on, importing nothing above it:
types and errors, the registries of tasks and policies, the policy
interface, presets, seeds, results CSVs and their statistics."""
