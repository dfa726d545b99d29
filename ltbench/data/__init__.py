"""Datasets: expert demonstrations, demonstration videos and DAgger
rollouts as Minari datasets, and pools merged from them."""
