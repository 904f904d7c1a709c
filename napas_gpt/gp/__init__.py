"""napas_gpt.gp"""
