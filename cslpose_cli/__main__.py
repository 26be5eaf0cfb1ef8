"""``python -m cslpose_cli`` = the ``cslpose`` command."""

from .cli import main

main()
