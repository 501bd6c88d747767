"""The bench: the true actuator-plant cascade (4), simulated exactly between sampling instants."""
