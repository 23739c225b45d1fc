"""Training: the compiled loop, learners' shared pieces, and the run folder."""
