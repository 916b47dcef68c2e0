"""Hand-written samplers and filters, and the bridge to arviz."""
