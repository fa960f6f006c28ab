"""Pipeline stages, one module each. Importing this package registers them (in pipeline order)."""

from stages import geometry  # noqa: F401
