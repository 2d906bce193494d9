"""SUMO networks shipped as package data (plain-XML sources and the built .net.xml)."""
