"""The old import path of the SQLite run store, kept for scripts and notebooks that use it:
`flexflip_cli.store` is the module `flexflip_cli.stores.sqlite` itself (so names, and patches
of them, are the one module's)."""

import sys

from flexflip_cli.stores import sqlite as _impl

sys.modules[__name__] = _impl
