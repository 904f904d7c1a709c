"""napas_gpt.twin"""
