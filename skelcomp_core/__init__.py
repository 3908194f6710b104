"""skelcomp core algorithms: pure numpy/scipy, no transport, no clock, no printing."""
