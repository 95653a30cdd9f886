"""Build a tiny SmolVLM backbone folder (config + tokenizer + processor, no weights) offline.

SmolVLA with ``load_vlm_weights=False`` only reads ``config.json``, the tokenizer and the
processor config of ``vlm_model_name``; this writes a ~400k-parameter variant of them, the recipe
of ``shared/docs/STACK-NOTES.md``, so SmolVLA trains on CPU without the hub.
"""

from __future__ import annotations

from pathlib import Path

SPECIAL = ["<pad>", "<unk>", "<|im_start|>", "<|im_end|>", "<end_of_utterance>",
           "<fake_token_around_image>", "<image>", "<global-img>", "<video>"]
SPECIAL += [f"<row_{i}_col_{j}>" for i in range(1, 7) for j in range(1, 7)]


def build_tiny_smolvlm(folder: str | Path) -> Path:
    """Write the tiny backbone into ``folder`` and return it."""
    from tokenizers import Tokenizer, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast
    from transformers.models.smolvlm import (
        SmolVLMConfig,
        SmolVLMImageProcessor,
        SmolVLMProcessor,
        SmolVLMVideoProcessor,
    )

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    bpe = Tokenizer(models.BPE(unk_token="<unk>"))
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    trainer = trainers.BpeTrainer(vocab_size=300, special_tokens=SPECIAL)
    corpus = ["pick the cube", "place the cube", "push the button", "open the drawer", "put the bowl on the plate"]
    bpe.train_from_iterator(corpus * 10, trainer)
    tok = PreTrainedTokenizerFast(
        tokenizer_object=bpe, pad_token="<pad>", unk_token="<unk>",
        extra_special_tokens={"fake_image_token": "<fake_token_around_image>", "image_token": "<image>",
                              "global_image_token": "<global-img>", "end_of_utterance_token": "<end_of_utterance>"},
    )
    config = SmolVLMConfig(
        text_config=dict(model_type="llama", vocab_size=len(tok), hidden_size=64, intermediate_size=128,
                         num_hidden_layers=4, num_attention_heads=2, num_key_value_heads=1, head_dim=32),
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                           image_size=64, patch_size=16),
        scale_factor=2, image_token_id=tok.convert_tokens_to_ids("<image>"), pad_token_id=tok.pad_token_id,
    )
    size = {"longest_edge": 64}
    processor = SmolVLMProcessor(
        SmolVLMImageProcessor(do_image_splitting=False, size=size, max_image_size=size), tok,
        SmolVLMVideoProcessor(do_image_splitting=False, size=size, max_image_size=size), image_seq_len=4,
    )
    config.save_pretrained(folder)
    processor.save_pretrained(folder)
    tok.save_pretrained(folder)
    return folder
