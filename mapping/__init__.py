"""Images → COLMAP map with per-point persistence priors."""
from mapping.persistent_map import PersistentMap

__all__ = ["PersistentMap"]
