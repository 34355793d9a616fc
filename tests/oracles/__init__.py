"""Plain numpy / torch reference implementations, used by the tests only: each computes what a
package function computes, the slow and obvious way, so that the tests can compare the compiled
kernels and the package's numpy paths against it."""
