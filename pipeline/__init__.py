"""basecal pipeline package."""
