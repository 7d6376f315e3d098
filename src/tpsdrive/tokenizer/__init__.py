"""Agent-Centric Tokenizer (paper Sec. 3.2): BEV map <-> L discrete token maps."""

from .configuration import TokenizerConfig
from .losses import agent_cell_mask, reconstruction_loss, split_error, squared_error_map
from .model import (
    OUT_CODES,
    OUT_COMMIT_LOSS,
    OUT_COMMIT_LOSS_PER_LEVEL,
    OUT_EMBEDDING,
    OUT_LOSS,
    OUT_PERPLEXITY,
    OUT_QUANTIZED,
    OUT_REC_LOSS,
    OUT_RECONSTRUCTION,
    OUT_RESTARTED,
    OUT_USAGE,
    OUT_VQ_LOSS,
    OUT_VQ_LOSS_PER_LEVEL,
    PHASES,
    AgentCentricTokenizer,
    Decoder,
    Encoder,
)
from .quantizer import Codebook, QuantizerOutput, ResidualQuantizer, kmeans, nearest_code

__all__ = [
    "AgentCentricTokenizer", "Codebook", "Decoder", "Encoder", "PHASES", "QuantizerOutput",
    "ResidualQuantizer", "TokenizerConfig", "agent_cell_mask", "kmeans", "nearest_code",
    "reconstruction_loss", "split_error", "squared_error_map",
    "OUT_CODES", "OUT_COMMIT_LOSS", "OUT_COMMIT_LOSS_PER_LEVEL", "OUT_EMBEDDING", "OUT_LOSS",
    "OUT_PERPLEXITY", "OUT_QUANTIZED", "OUT_REC_LOSS", "OUT_RECONSTRUCTION", "OUT_RESTARTED",
    "OUT_USAGE", "OUT_VQ_LOSS", "OUT_VQ_LOSS_PER_LEVEL",
]
