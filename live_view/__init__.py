"""live_view: the running stack in Foxglove, over the Foxglove WebSocket protocol."""
