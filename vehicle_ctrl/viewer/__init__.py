"""Drives in Foxglove: MCAP files of recordings and the live WebSocket view, from one drive-to-topics logger."""
