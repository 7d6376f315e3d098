"""Constrained reasoning decode of the backbone (decoder.py holds the whole description).

    config.py        DecodingConfig, ReasoningOutput
    constraints.py   the constraint tables (once per tokenizer) and masked_logprobs
    fast_paths.py    call-scoped fast forwards (merged LoRA, fused RMSNorm, Gated-DeltaNet step)
    steppers.py      one forward per generated token: cached and recompute
    decoder.py       ConstrainedDecoder.generate
"""

from .config import DecodingConfig, ReasoningOutput
from .constraints import ConstraintTables, constraint_tables, masked_logprobs, token_texts
from .decoder import ConstrainedDecoder, to_left_padding

__all__ = ["ConstrainedDecoder", "ConstraintTables", "DecodingConfig", "ReasoningOutput", "constraint_tables",
           "masked_logprobs", "to_left_padding", "token_texts"]
