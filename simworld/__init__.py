"""simworld package."""
