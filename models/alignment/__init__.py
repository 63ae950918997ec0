"""The language-model side: tokenizer and model factory, SFT, Bradley–Terry reward model, DPO."""
