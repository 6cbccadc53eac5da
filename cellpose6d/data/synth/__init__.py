"""data/synth stage."""
