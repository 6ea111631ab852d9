"""Command-line interface (top of the stack; imported by nothing else of ours)."""
