from .configuration_cosmos_policy import CosmosConfig

__all__ = ["CosmosConfig"]
