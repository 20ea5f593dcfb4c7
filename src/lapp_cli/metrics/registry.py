from lapp_cli.registry import Registry

METRICS = Registry("metric")
