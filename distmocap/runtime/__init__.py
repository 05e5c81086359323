"""The distributed runtime: tree nodes as processes that exchange wire messages (`wire`)."""
