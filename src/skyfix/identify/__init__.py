"""Aircraft identification (paper steps 2-3): tracks, CNN crop classifier, screening."""
