"""The offline tools: capture synthesis and its assets, the built-in captures, tracking, .skc stream
files, the evaluation against peer codecs, and the kernel cache."""
