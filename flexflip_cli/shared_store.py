"""The old import path of the PostgreSQL run store, kept for scripts and notebooks that use it:
`flexflip_cli.shared_store` is the module `flexflip_cli.stores.postgres` itself."""

import sys

from flexflip_cli.stores import postgres as _impl

sys.modules[__name__] = _impl
