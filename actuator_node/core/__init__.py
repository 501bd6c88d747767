"""The actuator's mathematics, importing only numpy and scipy: the model (3), the error sets of
Section III-A and between samples, the transition bounds of a switch, disclosure control, and an
in-process port for Algorithm 1."""
