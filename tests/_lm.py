"""Tiny configurations for tests that run the LM stages or the whole DAG (seconds, not minutes)."""

TINY_ALIGN = (
    "[align.build.tokenizer]\nvocab_size = 300\n"
    "[align.build.model]\nhidden_size = 32\nlayers = 1\nheads = 2\ncontext_length = 160\n"
    + "".join(
        f"[align.{kind}.loop]\nsteps = 4\nbatch_size = 4\nwarmup_steps = 1\nlog_every = 2\n"
        "checkpoint_every = 2\n"
        for kind in ("pretrain", "sft", "reward", "dpo")
    )
    + "[align.pretrain]\neval_prompts = 4\n"
    + "[align.pretrain.sampling]\nmax_new_tokens = 8\nsamples_per_prompt = 2\n"
    + "".join(
        f"[align.{kind}.loop]\nsteps = 2\nbatch_size = 4\nlog_every = 1\ncheckpoint_every = 1\n"
        f"[align.{kind}.sampling]\nmax_new_tokens = 8\n"
        f"[align.{kind}.monitor]\neval_every = 1\nprompts = 4\n"
        for kind in ("ppo", "grpo")
    )
    + "[align.ppo]\nepochs = 1\n[align.grpo]\ngroup_size = 2\n"
    + "[align.eval.sampling]\nmax_new_tokens = 8\nsamples_per_prompt = 2\n"
)


def tiny_pipeline_toml(root) -> str:
    """The whole DAG at test size (about 30 s on one core): tiny logs, networks and LMs."""
    return (
        f'[run]\nroot = "{root}"\n'
        "[simulate]\nsessions = 30\nprompts = 40\npairs = 60\ncorpus_documents = 100\n"
        + TINY_ALIGN
        + "[offline.loop]\nsteps = 20\nlog_every = 10\ncheckpoint_every = 10\n"
        + "selection_fqe_steps = 100\n"
        + "".join(f"[offline.{a}]\nhidden_sizes = [16]\n" for a in ("bc", "cql", "iql"))
        + "[ope]\nresamples = 50\nclone_steps = 50\n"
        + "[ope.fqe]\nhidden_sizes = [16]\nsteps = 50\nmin_steps = 0\n"
        + "[ope.state_ratio]\nhidden_sizes = [16]\nsteps = 200\n"
    )
