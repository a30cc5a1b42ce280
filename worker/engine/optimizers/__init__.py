"""Optimizers over open-loop input sequences: projected quasi-Newton in the input set, Boole's analytic bound."""
