"""``popup serve`` and ``popup job``: the annotation web app's commands."""

from __future__ import annotations

import argparse


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register ``serve`` and ``job`` (written by the web-app work)."""
