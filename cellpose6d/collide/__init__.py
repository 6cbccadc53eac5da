"""collide stage."""
