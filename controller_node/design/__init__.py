"""The case-file design layer: a case file (:mod:`protocol.casefile`) turned into the core's
objects, the designs a controller runs for a case (:class:`~.kinds.DesignKind`), the steps of one
design (negotiate, build, run), the switching design, resuming a stored contract, and the record
of a run. Above :mod:`controller_node.core`; nothing here talks to a network."""
