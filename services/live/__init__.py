"""The live services of a TI site, one process each, linked only by Zenoh topics (`topics`):
router, replay (the cameras), encoder (with its packing worker) and decoder (with its Rerun sink)."""
