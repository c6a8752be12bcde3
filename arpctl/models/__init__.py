"""Networks: layers, the Stage I tokenizer, encoders, the Stage II prior and the policy."""
