"""The sequence-level track-ID propagator."""
