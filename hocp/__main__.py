"""``python -m hocp``: the ``hocp`` command (:mod:`hocp.cli.entry`; hocp/__init__.py has
installed the early signal handlers by the time this runs)."""
from hocp.cli.entry import run

if __name__ == "__main__":
    run()
