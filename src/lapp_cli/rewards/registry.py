from lapp_cli.registry import Registry

REWARD_TERMS = Registry("reward term")
