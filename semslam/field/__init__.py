"""Neural fields: hash-grid encoding, SDF network, colour and semantic heads."""
