"""Sub-commands of the `cte-jax` command line (one module per command).

Each module defines `NAME`, `HELP` (one line), `EXAMPLE`, `add_arguments(parser)`
and `run(args) -> int`. [`cte_jax.cli`][cte_jax.cli] wires them together.
"""
