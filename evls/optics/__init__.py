"""Optics: the lens (pixel ⇄ ray), Snell refraction at the water surface, the refractive camera."""
