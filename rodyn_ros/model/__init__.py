"""The RoDyn model: the Robot-Dynamic tokenizer and (later) the mask-guided autoregressive transformer."""
