"""Motion data: AMASS reading, features, protocols, the processed store and the DataModule."""
