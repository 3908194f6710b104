"""Tracking: ARTICP (segmentation, the (n,c)-clustered k-d tree, hierarchical ICP, global fitting)."""
