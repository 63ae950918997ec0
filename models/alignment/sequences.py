"""What a model says about a batch of sequences (padded or packed): per-token log-probs,
completion log-probs, and a sequence classifier's score at each sequence's last token."""

from __future__ import annotations

import torch
from transformers import PreTrainedModel

from models.alignment.data import SequenceBatch


def token_logits(model: PreTrainedModel, batch: SequenceBatch) -> torch.Tensor:
    """Next-token logits ``[R, T, V]`` with explicit positions (layout invariant)."""
    return model(
        input_ids=batch.input_ids,
        attention_mask=batch.attention_mask,
        position_ids=batch.position_ids,
        use_cache=False,
    ).logits


def target_logps(logits: torch.Tensor, batch: SequenceBatch) -> tuple[torch.Tensor, torch.Tensor]:
    """log p(x_t | its prefix) of every completion token t, read from the logits of the
    position that predicts it (``batch.predictors``), zero elsewhere, and the completion mask:
    both ``[R, T]``."""
    logps = torch.log_softmax(logits.float(), dim=-1)
    rows = torch.arange(logits.shape[0]).unsqueeze(1)
    picked = logps[rows, batch.predictors.clamp(min=0), batch.input_ids]
    mask = batch.completion_mask
    return picked * mask, mask


def predicted_tokens(logits: torch.Tensor, batch: SequenceBatch) -> torch.Tensor:
    """The argmax token each position's predictor proposes for it: ``[R, T]``."""
    rows = torch.arange(logits.shape[0]).unsqueeze(1)
    return logits.argmax(-1)[rows, batch.predictors.clamp(min=0)]


def per_sequence_sum(values: torch.Tensor, mask: torch.Tensor, batch: SequenceBatch):
    """Σ over each sequence's masked positions of ``values [R, T]``: ``[N]``."""
    segments = torch.where(mask, batch.segment_ids, 0).reshape(-1)
    out = torch.zeros(batch.n_sequences, dtype=values.dtype, device=values.device)
    return out.index_add(0, segments, (values * mask).reshape(-1))


def completion_logps(model: PreTrainedModel, batch: SequenceBatch) -> torch.Tensor:
    """log π(y | x) = Σ_t log π(y_t | x, y_<t) over each sequence's completion tokens: ``[N]``."""
    picked, mask = target_logps(token_logits(model, batch), batch)
    return per_sequence_sum(picked, mask, batch)


def last_token_positions(batch: SequenceBatch) -> tuple[torch.Tensor, torch.Tensor]:
    """(row, column) of each sequence's last token, whatever the padding or packing: ``[N]``."""
    width = batch.segment_ids.shape[1]
    flat = torch.arange(batch.segment_ids.numel()).reshape(batch.segment_ids.shape)
    real = batch.segment_ids >= 0
    last = torch.full((batch.n_sequences,), -1, dtype=torch.long)
    last = last.scatter_reduce(0, batch.segment_ids[real], flat[real], reduce="amax")
    return last // width, last % width


def sequence_scores(model: PreTrainedModel, batch: SequenceBatch) -> torch.Tensor:
    """A sequence classifier's first output at each sequence's last token: ``[N]``.

    Reads the backbone's hidden states and applies the score head itself, so the token read is
    fixed by the layout rather than by searching for the pad id (which a tokenizer that pads
    with EOS would get wrong).
    """
    hidden = model.base_model(
        input_ids=batch.input_ids,
        attention_mask=batch.attention_mask,
        position_ids=batch.position_ids,
        use_cache=False,
    ).last_hidden_state
    rows, columns = last_token_positions(batch)
    return model.score(hidden[rows, columns])[:, 0].float()
