"""The actuator node over Zenoh: the contract service (declaration, error sets, contracts, the
bench's queryables and loop), the composite bench of several suppliers, and their plumbing."""
