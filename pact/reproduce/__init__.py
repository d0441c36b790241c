"""`pact reproduce`: the paper's experiments (H1-H3, model size, sequence length, prompting,
attention) run on our simulator with our library code, as a resumable pipeline that writes
docs/results/REPORT.md. See docs/reproduce.md."""
