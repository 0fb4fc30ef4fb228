"""The digital twin: the pure core (no I/O) that turns fixes and commands into estimates."""

from services.twin.compiled import use_source_keyed_cache

use_source_keyed_cache()
