"""The policy: tokenizer, PointNet, the autoregressive transformer, baselines, losses, training.

    model.py     PolicyConfig, PointPolicy (arch dpp | no-ar | point-policy), forward / generate
    tokenize.py  EpisodeData, tokenize(episodes) -> (arrays, attrs), load_vitra (VITRA-1M)
    dataset.py   PolicyDataset: samples (observation, next H hands) from tokenized arrays
    language.py  all-MiniLM-L6-v2 embeddings (offline), cached by text
    train.py     train(arrays, out_dir, stage=..., arch=...), load_policy, evaluate; torchrun entry
    synthetic.py tiny synthetic episodes for tests and benchmarks

Heavy imports (torch, sentence-transformers) happen inside these modules, never here.
"""
