"""SB3 / imitation agents. Hyperparameters become library keyword arguments here and only here."""
