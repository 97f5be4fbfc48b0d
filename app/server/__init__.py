"""The uvicorn server mohe runs under: connection limits, JSON for the errors uvicorn
answers itself, and its configuration from the settings."""
