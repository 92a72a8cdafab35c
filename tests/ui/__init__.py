"""Tests of the ops console (/ui) and the API routes it is built on."""
