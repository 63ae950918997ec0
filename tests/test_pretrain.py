"""Pretraining: corpus files, blocks, pass@k, throughput, the corpus the simulator writes and
what it must never contain."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from evals.lm import pass_at_k
from models.alignment.config import ModelConfig, TokenizerConfig
from models.alignment.factory import build_causal_lm, build_tokenizer
from models.alignment.pretrain import (
    document_blocks,
    is_held_out,
    split_corpus,
    training_flops_per_token,
)
from pipeline.io.assemble import SPLITS, prompt_split_key, split_of
from pipeline.io.corpus import CorpusError, paragraphs, read_corpus
from pipeline.simulate.corpus import corpus_documents, write_corpus
from pipeline.simulate.text import generate_text_world


def test_a_document_is_cut_into_blocks_whose_first_token_conditions_the_rest():
    blocks = document_blocks(list(range(10)), 4)
    assert [(b.prompt_ids, b.completion_ids) for b in blocks] == [
        ([0], [1, 2, 3]),
        ([4], [5, 6, 7]),
        ([8], [9]),
    ]
    # a last piece of one token has nothing to predict
    assert [len(b) for b in document_blocks(list(range(9)), 4)] == [4, 4]
    with pytest.raises(ValueError, match="at least 2"):
        document_blocks([1, 2], 1)


def test_pass_at_k_is_the_unbiased_estimator_worked_by_hand():
    correct = np.array([[1, 0, 0, 0], [1, 1, 1, 1], [0, 0, 0, 0]], dtype=bool)
    assert pass_at_k(correct, 1) == pytest.approx((0.25 + 1 + 0) / 3)
    # prompt 1: 1 − C(3, 2)/C(4, 2) = 1 − 3/6
    assert pass_at_k(correct, 2) == pytest.approx((0.5 + 1 + 0) / 3)
    assert pass_at_k(correct, 4) == pytest.approx(2 / 3)
    with pytest.raises(ValueError):
        pass_at_k(correct, 5)


def test_corpus_files_of_every_kind_are_read_document_by_document(tmp_path):
    (tmp_path / "a.txt").write_text("first para\nsecond line\n\n  \n\nnext one\n")
    (tmp_path / "b.jsonl").write_text('{"text": "json doc"}\n\n{"text": "  "}\n')
    pq.write_table(pa.table({"body": ["pq doc"]}), tmp_path / "c.parquet")
    corpus = read_corpus([tmp_path / "a.txt", tmp_path / "b.jsonl"])
    assert corpus.documents == ["first para\nsecond line", "next one", "json doc"]
    assert corpus.empty_dropped == 2
    assert read_corpus([tmp_path / "c.parquet"], text_field="body").documents == ["pq doc"]
    assert paragraphs("a\r\n\r\nb") == ["a", "b"]


def test_a_saved_dataset_is_a_corpus(tmp_path):
    from datasets import Dataset, DatasetDict

    DatasetDict(
        {
            "train": Dataset.from_dict({"text": ["x", "y"]}),
            "test": Dataset.from_dict({"text": ["z"]}),
        }
    ).save_to_disk(str(tmp_path / "ds"))
    assert read_corpus([tmp_path / "ds"]).documents == ["x", "y", "z"]


def test_bad_corpus_sources_name_the_file_and_line(tmp_path):
    (tmp_path / "bad.jsonl").write_text('{"text": "ok"}\n{"txt": "no"}\n')
    with pytest.raises(CorpusError, match=r"bad\.jsonl:2: no field 'text'"):
        read_corpus([tmp_path / "bad.jsonl"])
    (tmp_path / "worse.jsonl").write_text("not json\n")
    with pytest.raises(CorpusError, match=r"worse\.jsonl:1: not a JSON object"):
        read_corpus([tmp_path / "worse.jsonl"])
    with pytest.raises(CorpusError, match="no such corpus file"):
        read_corpus([tmp_path / "missing.txt"])
    (tmp_path / "model.bin").write_bytes(b"\0")
    with pytest.raises(CorpusError, match="not a corpus file"):
        read_corpus([tmp_path / "model.bin"])


def test_held_out_documents_are_chosen_by_their_text_so_copies_stay_together():
    tokenizer = build_tokenizer(["abc def"] * 4, TokenizerConfig(vocab_size=300))
    documents = [f"doc {i}" for i in range(200)] * 2
    split = split_corpus(tokenizer, documents, 64, 0.25)
    held = {d for d in documents if is_held_out(d, 0.25)}
    assert split.held_out_documents == 2 * len(held)
    assert 20 < len(held) < 80
    assert split.train_documents + split.held_out_documents == 400


def test_training_flops_per_token_count_non_embedding_parameters_and_attention():
    tokenizer = build_tokenizer(["abc"], TokenizerConfig(kind="char"))
    model = build_causal_lm(ModelConfig(hidden_size=32, layers=2, heads=2), tokenizer)
    embedding = model.get_input_embeddings().weight.numel()
    total = sum(p.numel() for p in {id(p): p for p in model.parameters()}.values())
    expected = 6 * (total - embedding) + 12 * 2 * 32 * 100
    assert training_flops_per_token(model, 100) == expected


@pytest.fixture(scope="module")
def world_and_corpus(tmp_path_factory):
    world = generate_text_world(seed=3, n_prompts=300, n_pairs=600, n_annotators=4)
    path = tmp_path_factory.mktemp("corpus") / "corpus.jsonl"
    summary = write_corpus(path, 3, 1500, world)
    documents = [json.loads(line)["text"] for line in path.read_text().splitlines()]
    return world, documents, summary


def test_no_logged_prompt_of_any_split_is_in_the_corpus(world_and_corpus):
    """The corpus teaches the task families, never a logged prompt: no prompt of the world (of
    any split: task prompts and pair prompts) occurs anywhere in a corpus document."""
    world, documents, summary = world_and_corpus
    assert summary["documents"] == len(documents) == 1500
    text = "\n\n".join(documents)
    prompts = {p["prompt"] for p in world.prompts} | {p["prompt"] for p in world.pairs}
    assert summary["excluded_prompts"] == len(prompts)
    splits = {
        s: [p for p in prompts if split_of(prompt_split_key(p), (0.8, 0.1, 0.1)) == s]
        for s in SPLITS
    }
    assert all(splits.values())
    for split, members in splits.items():
        leaked = [p for p in members if p in text]
        assert not leaked, f"{split} prompts in the corpus: {leaked[:3]}"


def test_the_corpus_teaches_every_family_in_several_phrasings(world_and_corpus):
    _, documents, _ = world_and_corpus
    text = "\n".join(documents)
    for marker in ("Compute ", "Reverse the string", "What does `", "The answer is", "A: ", " = "):
        assert marker in text
    assert any(not any(ch.isdigit() for ch in d) and "'" not in d for d in documents)  # filler


def test_the_corpus_is_a_pure_function_of_its_seed():
    a = corpus_documents(np.random.default_rng(5), 50, set())
    b = corpus_documents(np.random.default_rng(5), 50, set())
    assert a == b and len(set(a)) > 40


def test_split_digits_gives_every_digit_a_token_and_still_round_trips():
    texts = ["Compute 123 + 456.\n579"] * 20
    split = build_tokenizer(texts, TokenizerConfig(vocab_size=300, split_digits=True))
    whole = build_tokenizer(texts, TokenizerConfig(vocab_size=300))
    pieces = split.convert_ids_to_tokens(split("x 579", add_special_tokens=False)["input_ids"])
    assert pieces[-3:] == ["5", "7", "9"]
    assert len(whole("579", add_special_tokens=False)["input_ids"]) < 3
    assert split.decode(split(texts[0], add_special_tokens=False)["input_ids"]) == texts[0]
