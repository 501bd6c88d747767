"""Sets: the tolerance policy and the common interface (:mod:`.base`), the numerical kernels on
arrays (:mod:`.hull`), the explicit polytope (:mod:`.polytope`), small LPs (:mod:`.lp`) and the
lifted set (:mod:`.lifted`)."""
