"""Helpers the tests share: the glTF validator runner and real test cases from ../shared/data."""
