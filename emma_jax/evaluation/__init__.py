"""Decoding (greedy and beam search on a KV cache), task metrics and generation-based evaluation."""
