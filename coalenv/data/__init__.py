"""Shipped data: the certified gain table of PlatoonConfig.paper()."""
