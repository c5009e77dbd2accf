"""ris_controller"""
