"""simvehicle package."""
