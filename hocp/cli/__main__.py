"""``python -m hocp.cli``: the ``hocp`` command, as ``python -m hocp``."""
from hocp import _interrupt as _early

_early.install_cli()      # the handlers first, before the heavy imports

from hocp.cli.entry import run  # noqa: E402

if __name__ == "__main__":
    run()
