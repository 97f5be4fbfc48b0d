"""Live events and history: track lifecycle (`tracks`), the fan-out hub (`hub`), frames to
events and per-camera history (`recorder`), and the MQTT bridge (`mqtt`)."""
