"""The ``envmap-jax`` command, and the checks its subcommands share (for front ends that
wrap the library the same way: outputs checked before any work and written as one group,
finite numbers, resource limits)."""

from ._common import (
    OutputGroup as OutputGroup,
    UsageError as UsageError,
    check_outputs as check_outputs,
    check_sh_order as check_sh_order,
    finite_floats as finite_floats,
)
from ._main import build_parser as build_parser, main as main
