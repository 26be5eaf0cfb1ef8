"""``python -m cslpose_cli`` = the ``cslpose`` command."""

from .cli import main

if __name__ == "__main__":  # not in a process that multiprocessing spawns (it imports this as __mp_main__)
    main()
