"""Serving: the Zenoh protocol (key expressions and msgpack schemas), the backbone process that
owns the exported transformer, the head workers, the latency-budget monitor, the HTTP gateway
and `pact up`.

May import: export's bundle loader, model's torch-free config, zenoh, fastapi. Never imports
model's training code or torch.
"""
