"""The PettingZoo environment: churn, messages, spaces, fusion execution, reward, rendering."""
