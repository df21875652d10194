"""basecal synth package."""
