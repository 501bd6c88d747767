"""The MPC (18)-(19) over an explicit C (:mod:`.mpc`) or a lifted one (:mod:`.tube_mpc`), the
offline row pruning, the target calculator and Remark 1's terminal ingredients."""
