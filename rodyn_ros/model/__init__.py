"""The RoDyn model: the Robot-Dynamic tokenizer, the mask-guided autoregressive transformer, the world model
that joins them (one-shot and stepwise rollouts), the learned mask extractor, and their checkpoint kinds."""
