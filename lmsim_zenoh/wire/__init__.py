"""The wire contract: one message dataclass and decoder per key (protocol), and the plausibility of per-step
payloads.
"""
