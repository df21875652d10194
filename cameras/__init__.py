"""basecal cameras package."""
