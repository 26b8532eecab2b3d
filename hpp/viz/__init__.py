"""Pictures for checking data and predictions by eye (matplotlib, Agg backend)."""
