"""propwatch's wire contract: messages (msgspec Structs), their codec, and the key space."""
