"""skybid package."""
