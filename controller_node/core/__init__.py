"""The mathematics of the paper, importing only numpy, scipy and the solvers (PIQP, DAQP): the
plant and its models, constraints, sets, robust control invariant sets and their certificates,
the MPC and the target calculator, Algorithm 1 over an abstract actuator port, and the run-time
loop. Nothing here reads a file, talks to a network or knows a case (docs/architecture.md)."""
