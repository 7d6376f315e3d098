"""Agent-Centric Tokenizer (paper Sec. 3.2): BEV map <-> L discrete token maps."""

from .configuration import TokenizerConfig
from .losses import agent_cell_mask, reconstruction_loss, split_error, squared_error_map
from .model import PHASES, AgentCentricTokenizer, Decoder, Encoder
from .quantizer import Codebook, QuantizerOutput, ResidualQuantizer, kmeans, nearest_code

__all__ = [
    "AgentCentricTokenizer", "Codebook", "Decoder", "Encoder", "PHASES", "QuantizerOutput",
    "ResidualQuantizer", "TokenizerConfig", "agent_cell_mask", "kmeans", "nearest_code",
    "reconstruction_loss", "split_error", "squared_error_map",
]
