"""Pure core of the mapping service: retained data set, GP map, grids and isobaths.

No bus, no files, no clock: vehicle time comes in with each batch.
"""

from services.mapping.core.core import MappingCore, Sample

__all__ = ["MappingCore", "Sample"]
