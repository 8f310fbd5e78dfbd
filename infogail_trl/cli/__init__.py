"""Command-line entry points: infogail-train, infogail-eval, infogail-record, infogail-demos."""
