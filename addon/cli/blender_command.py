"""``blender -c pbvr render|reference|info|merge ...``: the command line of ``python -m pbvr`` as a
command of the Blender that has the extension installed (no other Python needed). Registered with
the extension by the package's ``register()``, above :mod:`.registration`: the command line itself
registers the extension's classes (:mod:`.cli_render`), so registration must not import it."""
from __future__ import annotations

from ..scene import compat

handle = None  # the registered command (None: not registered, or a Blender without extension commands)


def cli_command(argv) -> int:
    """Run the command line with ``argv``; its exit code."""
    from . import main as cli  # the command line is imported only when a command runs

    return cli.main(list(argv))


def register() -> None:
    global handle
    if handle is None:
        handle = compat.register_cli_command("pbvr", cli_command)


def unregister() -> None:
    global handle
    compat.unregister_cli_command(handle)
    handle = None
