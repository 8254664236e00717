"""A small byte-level fast tokenizer carrying Qwen3-VL's special tokens, for tests and smoke runs.

No tokenizer files can be downloaded in tests, so this builds one with the `tokenizers` library: 256
byte tokens (no merges, so any UTF-8 text encodes) followed by Qwen3-VL's special tokens in Qwen's order.
Saved with `save_pretrained`, it loads through `AutoTokenizer.from_pretrained` exactly like the real
Qwen3-VL-2B tokenizer, so the model's loading code path is the same for both.
"""

from __future__ import annotations

from tokenizers import Tokenizer, decoders, models, pre_tokenizers
from transformers import PreTrainedTokenizerFast

# Qwen3-VL's special tokens, in the order of its vocabulary (ids 151643.. in the real tokenizer).
QWEN3_VL_SPECIAL_TOKENS: tuple[str, ...] = (
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|object_ref_start|>",
    "<|object_ref_end|>",
    "<|box_start|>",
    "<|box_end|>",
    "<|quad_start|>",
    "<|quad_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|vision_pad|>",
    "<|image_pad|>",
    "<|video_pad|>",
)


def build_tiny_tokenizer() -> PreTrainedTokenizerFast:
    """Byte-level tokenizer (vocab 256 + 14 specials = 270) with Qwen3-VL's special tokens."""
    byte_alphabet = sorted(pre_tokenizers.ByteLevel.alphabet())  # 256 printable stand-ins for bytes
    vocab = {symbol: index for index, symbol in enumerate(byte_alphabet)}
    tokenizer = Tokenizer(models.BPE(vocab=vocab, merges=[]))
    tokenizer.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True)
    tokenizer.decoder = decoders.ByteLevel()
    tokenizer.add_special_tokens(list(QWEN3_VL_SPECIAL_TOKENS))
    return PreTrainedTokenizerFast(
        tokenizer_object=tokenizer,
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
        padding_side="left",
        extra_special_tokens={},
    )
