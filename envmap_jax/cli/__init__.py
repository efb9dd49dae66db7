"""The ``envmap-jax`` command."""

from ._main import build_parser as build_parser, main as main
