"""The experiments that `taskkb reproduce` runs: the paper's Section IV and more."""
