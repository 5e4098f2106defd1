"""The suite runs in float64 (enabled explicitly, as the package does on import)."""

import jax

jax.config.update("jax_enable_x64", True)
