"""Sub-commands of ``testbed``.

Each module here defines ``register(subparsers) -> None``, which adds one sub-command whose
handler is set with ``parser.set_defaults(handler=fn)``; ``fn(args) -> int`` returns the exit
code. Modules are discovered in name order, so adding a command is adding a file.
"""
