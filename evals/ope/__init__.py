"""Off-policy evaluation: importance sampling, doubly robust and direct estimates, intervals."""
