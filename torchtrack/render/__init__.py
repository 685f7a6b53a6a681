"""Headless moderngl/EGL renderer: shaded RGB, silhouette, depth, triangle ids."""
