"""Running things, not the method: result folders, batches, Table 3 pairs, back-end comparisons, peers."""
