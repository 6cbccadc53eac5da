"""Application entry points: demo, estimate, predict."""
