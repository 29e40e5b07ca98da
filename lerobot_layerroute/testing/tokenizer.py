"""A tiny WordPiece tokenizer that stands in for PaliGemma's in offline tests.

pi0.5 writes the discretised state into the prompt
(``f"Task: {task}, State: {s_1 s_2 ...};\\nAction: "`` with every ``s_i`` in 0..255), so
the vocabulary holds the integers ``"0"`` .. ``"255"`` as whole tokens, the template's
words, the words of the given texts, and every printable ASCII character (alone and as a
``##`` continuation) so that any other ASCII word still tokenizes without ``[UNK]``.
The vocabulary is built explicitly (no trainer), so the files are byte-for-byte
deterministic, and it never exceeds :data:`MAX_VOCAB` (the ``tiny`` preset's embedding).
"""

from __future__ import annotations

import string
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

#: Size of the ``tiny`` preset's embedding table; the tokenizer never exceeds it.
MAX_VOCAB = 1024

PAD, UNK, BOS, EOS = "[PAD]", "[UNK]", "[BOS]", "[EOS]"
SPECIAL_TOKENS = (PAD, UNK, BOS, EOS)  # PAD first: pad token id 0

#: The words of pi0.5's prompt template plus a few common task words.
TEMPLATE_TEXTS = (
    "Task: pick up the object, State: 0 1 2;\nAction: ",
    "Push the T-shaped block onto the T-shaped target.",
    "push pick place put move open close grasp lift insert transfer the a an to on in into "
    "of and with from cube block object peg socket red blue green left right top bottom",
)


def pi05_prompt(task: str, state_bins: Sequence[int]) -> str:
    """The prompt pi0.5's processor builds from a task and a discretised state."""
    cleaned = task.strip().replace("_", " ").replace("\n", " ")
    return f"Task: {cleaned}, State: {' '.join(map(str, state_bins))};\nAction: "


def character_tokens() -> list[str]:
    """Every printable non-space ASCII character, alone and then as a ``##`` continuation."""
    chars = [c for c in string.printable if not c.isspace()]
    return [*chars, *(f"##{c}" for c in chars)]


def build_wordpiece_backend(base: Sequence[str], texts: Sequence[str], max_vocab: int, unk_token: str):
    """A ``tokenizers`` WordPiece tokenizer over ``base`` plus the words of ``texts`` (no trainer).

    The vocabulary is ``base`` (ordered, de-duplicated) followed by the words of ``texts``
    (BERT pre-tokenization) not already in it, most frequent first, ties in alphabetical
    order, cut at ``max_vocab`` entries in all; so the result is byte-for-byte deterministic.
    The caller adds special tokens or a post-processor.
    """
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers

    pre_tokenizer = pre_tokenizers.BertPreTokenizer()
    # dict.fromkeys: ordered de-duplication (e.g. the digits are both numbers and characters).
    base = list(dict.fromkeys(base))

    counts: Counter[str] = Counter()
    for text in texts:
        counts.update(word for word, _ in pre_tokenizer.pre_tokenize_str(text))
    seen = set(base)
    words = [w for w, _ in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])) if w not in seen]
    vocab_list = base + words[: max(0, max_vocab - len(base))]
    vocab = {token: i for i, token in enumerate(vocab_list)}

    tokenizer = Tokenizer(models.WordPiece(vocab=vocab, unk_token=unk_token, max_input_chars_per_word=100))
    tokenizer.pre_tokenizer = pre_tokenizer
    tokenizer.decoder = decoders.WordPiece(prefix="##")
    return tokenizer


def _build_backend(texts: Sequence[str]):
    from tokenizers import processors

    numbers = [str(i) for i in range(256)]
    tokenizer = build_wordpiece_backend(
        [*SPECIAL_TOKENS, *numbers, *character_tokens()], (*TEMPLATE_TEXTS, *texts), MAX_VOCAB, UNK
    )
    # PaliGemma's tokenizer starts every prompt with <bos>; mimic it.
    bos_id = tokenizer.token_to_id(BOS)
    tokenizer.post_processor = processors.TemplateProcessing(
        single=f"{BOS} $A", pair=f"{BOS} $A $B", special_tokens=[(BOS, bos_id)]
    )
    return tokenizer


def build_tiny_tokenizer(out_dir: Path, texts: Sequence[str] = ()) -> Path:
    """Write a tokenizer loadable with ``AutoTokenizer.from_pretrained(str(out_dir))`` offline.

    Args:
        out_dir: Directory to write ``tokenizer.json``, ``tokenizer_config.json`` and
            ``special_tokens_map.json`` into (created if missing).
        texts: Extra strings (e.g. task descriptions) whose words become whole tokens.

    Returns:
        ``out_dir`` as a :class:`~pathlib.Path`.
    """
    from transformers import PreTrainedTokenizerFast

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    fast = PreTrainedTokenizerFast(
        tokenizer_object=_build_backend(texts),
        pad_token=PAD,
        unk_token=UNK,
        bos_token=BOS,
        eos_token=EOS,
        padding_side="right",
        model_max_length=MAX_VOCAB,
    )
    fast.save_pretrained(str(out_dir))
    return out_dir
