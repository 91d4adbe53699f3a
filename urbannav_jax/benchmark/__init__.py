"""``urbannav benchmark``: every Table 1 method, the Table 3 ablations and the data-scaling runs,
each over several seeds, then the paper's tables with 95% intervals, the scaling figure and the
closed-loop tables (``OUT/benchmark.md``).

Modules: ``plan`` (the jobs and their configs; pure), ``runner`` (checks, training, progress,
resuming), ``intervals`` (mean and Student-t interval), ``report`` (tables, ordering, benchmark.md),
``scaling`` (scaling.csv and the figure), ``closed_loop`` (seed 0 of each method in the sim).
Importing this package stays light: nothing here imports jax until the command runs.
"""


def main(argv: list[str] | None = None) -> int:
    from urbannav_jax.benchmark.runner import main as run_main

    return run_main(argv)
