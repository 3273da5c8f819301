"""Research on agents that beat the operator rules (issue 6): demonstrator rules, behaviour
cloning in the paper's action encoding, TD3 fine-tuning."""
