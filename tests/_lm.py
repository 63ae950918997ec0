"""A tiny language-model configuration for tests that run the LM stages (seconds, not minutes)."""

TINY_ALIGN = (
    "[align.build.tokenizer]\nvocab_size = 300\n"
    "[align.build.model]\nhidden_size = 32\nlayers = 1\nheads = 2\ncontext_length = 160\n"
    + "".join(
        f"[align.{kind}.loop]\nsteps = 4\nbatch_size = 4\nwarmup_steps = 1\nlog_every = 2\n"
        "checkpoint_every = 2\n"
        for kind in ("sft", "reward", "dpo")
    )
    + "[align.eval.sampling]\nmax_new_tokens = 8\nsamples_per_prompt = 2\n"
)
