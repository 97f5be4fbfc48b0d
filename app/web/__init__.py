"""The browser UI's static assets (static/): fleet, camera and calibration pages."""
