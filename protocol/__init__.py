"""skelcomp wire protocol: the one place that turns messages into bytes and back."""
