"""Transport: message schemas, msgpack codec, shared-memory rings and stores, node base class."""
