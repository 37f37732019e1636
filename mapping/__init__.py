"""Images → COLMAP map with per-point persistence priors."""
