"""Pipeline stages, one module each. Importing this package registers them (in pipeline order) and the
derived views (ingest views first: later views read them)."""

from datagen.ingest import views as _ingest_views  # noqa: F401
from stages import candidates, geometry, prior_fit, refine, rules, sample, select, sizes, views  # noqa: F401
