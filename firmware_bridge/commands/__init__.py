"""Sub-commands of the ``polyslam`` CLI: one module each, exposing ``register(subparsers)``.

``register`` adds an ``argparse`` sub-parser and sets ``handler=`` to a function taking the
parsed ``argparse.Namespace`` and returning the process exit code.
"""
