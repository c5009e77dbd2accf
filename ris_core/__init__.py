"""ris_core"""
